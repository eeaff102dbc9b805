"""dcc-import-checkpoint: a state_dict in the authors' format -> our policy file, and its refusals."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from dcc_core.policy import load_any_policy, load_policy
from dcc_core.policy.checkpoint import main, read_state_dict
from dcc_core.policy.model import DCCNet, make_lively
from tests.test_model import world_states

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def net() -> DCCNet:
    return make_lively(DCCNet().eval(), seed=5)


def _save(state_dict: dict[str, torch.Tensor], path: Path, legacy: bool = False) -> Path:
    torch.save(state_dict, path, _use_new_zipfile_serialization=not legacy)
    return path


@pytest.mark.parametrize("legacy", [False, True])
def test_import_round_trip_keeps_weights_and_decisions(net: DCCNet, tmp_path: Path, legacy: bool,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    src = _save(net.state_dict(), tmp_path / "128000.pth", legacy)
    assert main([str(src), str(tmp_path / "out" / "policy.pt"), "--comm-mode", "rr-n2"]) == 0
    assert "wrote" in capsys.readouterr().out
    policy = load_policy(tmp_path / "out" / "policy.pt")
    assert policy.comm_mode == "rr-n2"
    ours = policy.state_dict()
    assert all(torch.equal(ours[k], v) for k, v in net.state_dict().items())
    for inputs in world_states(net, seed=30, map_size=12, num_agents=10, steps=2):
        args = (inputs.obs, inputs.last_act, inputs.positions, inputs.hidden, "dcc")
        expected = net.step(*args)
        got = policy.step_batched(*args)
        assert torch.equal(got[0], expected[0]) and torch.equal(got[2], expected[2])
        assert torch.allclose(got[1], expected[1], atol=1e-6, rtol=0)


def _broken(net: DCCNet, kind: str) -> dict[str, torch.Tensor]:
    state_dict = dict(net.state_dict())
    if kind == "missing":
        del state_dict["comm.reply_comm.head_agg.bias"]
        del state_dict["adv.weight"]
    elif kind == "unexpected":
        state_dict["comm.extra.weight"] = torch.zeros(3)
    elif kind == "misshaped":
        state_dict["recurrent.weight_ih"] = torch.zeros(768, 260)
    elif kind == "integer":
        state_dict["state.bias"] = torch.zeros(1, dtype=torch.long)
    return state_dict


@pytest.mark.parametrize("kind, names", [
    ("missing", ["missing keys", "comm.reply_comm.head_agg.bias", "adv.weight"]),
    ("unexpected", ["unexpected keys", "comm.extra.weight"]),
    ("misshaped", ["mis-shaped keys", "recurrent.weight_ih [768, 260] (expected [768, 261])"]),
    ("integer", ["non-float keys", "state.bias"]),
])
def test_mismatching_state_dict_is_refused_with_key_names(net: DCCNet, tmp_path: Path, kind: str, names: list[str],
                                                          capsys: pytest.CaptureFixture[str]) -> None:
    src = _save(_broken(net, kind), tmp_path / "bad.pth")
    dst = tmp_path / "bad.pt"
    assert main([str(src), str(dst)]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("dcc-import-checkpoint: error:") and "\n" not in err
    for name in names:
        assert name in err
    assert not dst.exists()
    with pytest.raises(ValueError, match=names[0]):
        load_any_policy(src)


def test_files_that_are_no_state_dict_are_refused(net: DCCNet, tmp_path: Path) -> None:
    (tmp_path / "junk.pth").write_bytes(b"\x00garbage")
    torch.save({"model": net.state_dict(), "step": 3}, tmp_path / "wrapped.pth")
    torch.save([torch.zeros(2)], tmp_path / "list.pth")
    for name, message in (("absent.pth", "does not exist"), ("junk.pth", "not a PyTorch state_dict"),
                          ("wrapped.pth", "non-tensor entries model, step"), ("list.pth", "holds a list")):
        with pytest.raises(ValueError, match=message) as error:
            read_state_dict(tmp_path / name)
        assert "\n" not in str(error.value)


def test_policy_file_as_source_is_refused(net: DCCNet, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    src = _save(net.state_dict(), tmp_path / "sd.pth")
    assert main([str(src), str(tmp_path / "p.pt")]) == 0
    assert main([str(tmp_path / "p.pt"), str(tmp_path / "q.pt")]) == 1
    assert "TorchScript file" in capsys.readouterr().err


def test_console_script_exits_non_zero_with_one_line(net: DCCNet, tmp_path: Path) -> None:
    src = _save(_broken(net, "missing"), tmp_path / "bad.pth")
    script = shutil.which("dcc-import-checkpoint", path=str(Path(sys.executable).parent))
    command = [script] if script else [sys.executable, "-m", "dcc_core.policy.checkpoint"]
    done = subprocess.run([*command, str(src), str(tmp_path / "x.pt")], capture_output=True, text=True,
                          timeout=120, cwd=ROOT)
    assert done.returncode == 1
    assert done.stderr.strip().count("\n") == 0 and "adv.weight" in done.stderr
