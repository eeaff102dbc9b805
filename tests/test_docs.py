"""The documents' commands run as written: every shell block marked `<!-- runnable -->` in README.md and
docs/running.md is run from the repository root (real nodes, real DDS, its own domain) and must exit 0."""

from __future__ import annotations

import re
import subprocess

import pytest

from .conftest import ROOT

DOCUMENTS = ("README.md", "docs/running.md")
BLOCK = re.compile(r"<!-- runnable -->\n```bash\n(.*?)```", re.S)


def runnable_blocks() -> list[tuple[str, int, str]]:
    return [(doc, i, body) for doc in DOCUMENTS for i, body in enumerate(BLOCK.findall((ROOT / doc).read_text()))]


def test_the_documents_mark_their_commands_runnable() -> None:
    counts = {doc: sum(1 for d, _, _ in runnable_blocks() if d == doc) for doc in DOCUMENTS}
    assert counts["README.md"] >= 2 and counts["docs/running.md"] >= 4, counts


@pytest.mark.ros
@pytest.mark.parametrize(("doc", "index", "body"),
                         [pytest.param(*block, id=f"{block[0]}:{block[1]}") for block in runnable_blocks()])
def test_runnable_block_runs_as_written(doc: str, index: int, body: str, ros_env: dict[str, str]) -> None:
    env = {k: v for k, v in ros_env.items() if k != "DCC_SWARM_KEY"}
    done = subprocess.run(["bash", "-euo", "pipefail", "-c", body], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=900)
    assert done.returncode == 0, f"{doc}, runnable block {index}:\n{body}\n{done.stdout[-3000:]}{done.stderr[-3000:]}"
