from glob import glob

from setuptools import find_packages, setup

package_name = "dcc_ros"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(exclude=["test"]),
    data_files=[
        ("share/ament_index/resource_index/packages", ["resource/" + package_name]),
        ("share/" + package_name, ["package.xml"]),
        ("share/" + package_name + "/launch", glob("launch/*.py")),
        ("share/" + package_name + "/config", glob("config/*.yaml") + glob("config/*.xml")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="dcc-ros maintainers",
    maintainer_email="maintainers@dcc-ros.org",
    description="Decentralized DCC swarm over ROS 2: simulator, agents, monitor, pose sources",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "dcc_sim = dcc_ros.sim_node:main",
            "dcc_agent = dcc_ros.agent_node:main",
            "dcc_monitor = dcc_ros.monitor_node:main",
            "dcc_fake_robots = dcc_ros.fake_robots:main",
            "dcc-swarm = dcc_ros.swarm:main",
        ],
    },
)
