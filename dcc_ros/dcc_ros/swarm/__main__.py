import sys

from dcc_ros.swarm.cli import main

sys.exit(main())
