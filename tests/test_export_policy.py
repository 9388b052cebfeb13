"""`mddpg export-policy`: the stored actor as a file that plain PyTorch (or an ONNX
runtime) runs where mddpg cannot be imported, giving the stored policy's env actions."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from mddpg_cli.cli import app
from mddpg_cli.envs import make_env
from mddpg_cli.playback import actor_from_policy
from mddpg_cli.store import Store
from tests.conftest import TINY_CLI, connected

runner = CliRunner()
ENV = "InvertedPendulum-v5"  # action bounds [-3, 3]: the rescaling shows


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A real tiny run with a final and a best policy."""
    db = tmp_path_factory.mktemp("export") / "runs.db"
    result = runner.invoke(
        app,
        [
            *("train", "--db", str(db), *TINY_CLI, "--algo", "ddpg", "--env", ENV),
            *("--steps", "600", "--eval-every", "200"),
        ],
    )
    assert result.exit_code == 0, result.output
    return db


def observations(n: int = 32) -> np.ndarray:
    """Real observations of the env along random-action episodes."""
    env, _ = make_env(ENV)
    obs, _ = env.reset(seed=3)
    rows = []
    for _ in range(n):
        rows.append(obs)
        obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
        if terminated or truncated:
            obs, _ = env.reset()
    env.close()
    return np.asarray(rows, dtype=np.float32)


def stored_actions(db: Path, kind: str, obs: np.ndarray) -> np.ndarray:
    """The env actions of the stored policy, computed the way replay and evaluation do."""
    policy = Store(str(db)).policy(1, kind)
    net, params = actor_from_policy(policy)
    with torch.no_grad():
        unit = net(params, torch.from_numpy(obs).unsqueeze(0))[0].numpy()  # [B, act] in [-1, 1]
    _, info = make_env(ENV)
    return info.to_env(unit)


SITE_PACKAGES = str(Path(torch.__file__).resolve().parents[1])

# Run by a Python with the site-packages of torch on its path and nothing else: no
# working directory, no PYTHONPATH, no .pth files (mddpg's editable install is one).
WITHOUT_MDDPG = """
import json, sys
sys.path.insert(0, {site!r})
try:
    import mddpg_cli
except ImportError:
    pass
else:
    raise SystemExit("mddpg_cli is importable here: " + mddpg_cli.__file__)
obs = json.load(open("obs.json"))
{run}
print(json.dumps({{"actions": actions, "env_id": env_id}}))
"""

RUN_TORCHSCRIPT = """
import torch
actor = torch.jit.load("actor.pt")
actions = actor(torch.tensor(obs, dtype=torch.float32)).tolist()
env_id = actor.env_id
"""

RUN_ONNX = """
import numpy as np, onnx, onnxruntime
session = onnxruntime.InferenceSession("actor.onnx")
actions = session.run(["action"], {"obs": np.asarray(obs, dtype=np.float32)})[0].tolist()
env_id = {p.key: p.value for p in onnx.load("actor.onnx").metadata_props}["env_id"]
"""


def run_without_mddpg(folder: Path, code: str, obs: np.ndarray) -> tuple[np.ndarray, str]:
    (folder / "obs.json").write_text(json.dumps(obs.tolist()))
    script = WITHOUT_MDDPG.format(site=SITE_PACKAGES, run=code)
    done = subprocess.run(
        [sys.executable, "-I", "-S", "-c", script],
        cwd=folder,
        capture_output=True,
        text=True,
        env={"PATH": "/usr/bin:/bin"},
    )
    assert done.returncode == 0, done.stderr
    answer = json.loads(done.stdout.splitlines()[-1])
    return np.asarray(answer["actions"]), answer["env_id"]


def export(db: Path, out: Path, *args: str) -> str:
    result = runner.invoke(app, ["export-policy", "1", "--db", str(db), "--out", str(out), *args])
    assert result.exit_code == 0, result.output
    return result.stdout


@pytest.mark.parametrize("kind", ["final", "best"])
def test_torchscript_file_gives_the_stored_policys_actions_without_mddpg(
    trained: Path, tmp_path: Path, kind: str
) -> None:
    printed = export(trained, tmp_path / "actor.pt", "--checkpoint", kind)
    assert f"{kind} policy" in printed and f"on {ENV}" in printed
    obs = observations()
    actions, env_id = run_without_mddpg(tmp_path, RUN_TORCHSCRIPT, obs)
    expected = stored_actions(trained, kind, obs)
    assert actions.shape == expected.shape == (len(obs), 1)
    np.testing.assert_allclose(actions, expected, atol=1e-5)
    assert env_id == ENV


def test_exported_actions_lie_in_the_envs_bounds_not_in_tanh_units(
    trained: Path, tmp_path: Path
) -> None:
    # A tiny run's actor is far from saturated (and LayerNorm undoes any scaling of the
    # observations): scaled by 100, the stored weights drive the tanh to +-1 for sure.
    db = tmp_path / "saturated.db"
    with connected(trained) as source, connected(db) as copy:
        source.backup(copy)  # with the rows still in the WAL file, unlike a file copy
    with connected(db) as con:
        (row,) = con.execute("select params from policies where kind = 'final'").fetchone()
        params = np.frombuffer(row, dtype=np.float32) * np.float32(100.0)
        con.execute("update policies set params = ? where kind = 'final'", (params.tobytes(),))
    export(db, tmp_path / "actor.pt")
    obs = observations()
    actions, _ = run_without_mddpg(tmp_path, RUN_TORCHSCRIPT, obs)
    np.testing.assert_allclose(actions, stored_actions(db, "final", obs), atol=1e-5)
    assert np.all(np.abs(actions) <= 3.0) and np.abs(actions).max() > 2.9  # bounds [-3, 3]


def test_onnx_file_gives_the_stored_policys_actions_without_mddpg(
    trained: Path, tmp_path: Path
) -> None:
    pytest.importorskip("onnxruntime", reason="the onnx extra is not installed")
    export(trained, tmp_path / "actor.onnx")
    obs = observations()
    actions, env_id = run_without_mddpg(tmp_path, RUN_ONNX, obs)
    np.testing.assert_allclose(actions, stored_actions(trained, "final", obs), atol=1e-5)
    assert env_id == ENV


def test_onnx_without_its_packages_is_one_line_saying_what_to_install(
    trained: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setitem(sys.modules, "onnxscript", None)  # as if not installed
    out = tmp_path / "actor.onnx"
    result = runner.invoke(app, ["export-policy", "1", "--db", str(trained), "--out", str(out)])
    assert result.exit_code == 1, result.output
    assert "pip install 'mddpg[onnx]'" in result.stderr and result.stderr.count("\n") == 1
    assert not out.exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["1", "--out", "actor.pkl"], "unknown suffix"),
        (["1", "--out", "no/such/dir/actor.pt"], "does not exist"),
        (["7", "--out", "actor.pt"], "no run with id 7"),
    ],
)
def test_bad_export_policy_input_is_one_line_and_writes_nothing(
    trained: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    args: list[str],
    message: str,
) -> None:
    monkeypatch.chdir(tmp_path)
    result = runner.invoke(app, ["export-policy", *args, "--db", str(trained)])
    assert result.exit_code == 1, result.output
    assert message in result.stderr and result.stderr.count("\n") == 1
    assert "Traceback" not in result.output and list(tmp_path.iterdir()) == []


def test_without_out_the_policy_file_lands_beside_the_database_and_is_named(
    trained: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    result = runner.invoke(app, ["export-policy", "1", "--db", str(trained)])
    assert result.exit_code == 0, result.output
    written = trained.parent / "actor-run-1-final.pt"
    assert written.exists() and list(elsewhere.iterdir()) == []
    assert f"wrote {written}" in result.stderr
