"""A training run killed (SIGKILL) right after a checkpoint and resumed ends with the same model,
byte for byte, and the same validation history as a run never stopped (CPU, a tiny budget).

Each run is a subprocess: this file run as a script (``python tests/test_resume.py``). A run to
be killed reports on stdout when the chosen checkpoint is complete and then waits; the test kills
it on that line (no sleeps), then resumes in a fresh process.
"""

from __future__ import annotations

import io
import json
import os
import signal
import subprocess
import sys
import zipfile
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch as th

from floodrl.config import Params, Ppo, Train, replace
from floodrl.experiment import callbacks
from floodrl.experiment.callbacks import MODEL_FILE, RESUME_FILE, STATE_FILE, load_state
from floodrl.experiment.resume import digests
from floodrl.experiment.train import train_agent
from floodrl.sim.fixtures import make_tile

TILE_PX = 300  # 600 m tiles: short episodes, feasible spawns
# 2 envs × 16 decisions a rollout: checkpoints at 32, 64, …; validations at 64 and 128; every
# episode (15 decisions) ends inside a rollout, so a checkpoint holds episodes in flight.
TOTAL, ROLLOUT = 160, 32
CHECKPOINT_LINE = "checkpoint written at "


def resume_params() -> Params:
    """Tiny PPO with every piece of state a resume must carry: a reward normaliser, a linear
    learning-rate schedule, a critic warm-up that ends mid-run, minibatch shuffling."""
    params = Params()
    return replace(
        params,
        fleet=replace(params.fleet, horizon_s=12.0),
        ppo=Ppo(n_steps=ROLLOUT // 2, batch_size=16, n_epochs=2, lr_schedule="linear",
                normalize_reward=True),
        train=Train(total_timesteps=TOTAL, n_envs=2, eval_every_steps=64,
                    checkpoint_every_steps=ROLLOUT, critic_warmup_steps=48, eval_seeds=1,
                    augment="none", val_augment=False, progress_bar=False, torch_threads=1,
                    device="cpu"),
    )


def run_training(out: Path, kill_at: int | None) -> None:
    """Train into ``out`` (``agent.zip``, ``ckpt/``, ``history.json``); with ``kill_at``, print a
    line when the checkpoint of that step is written and block until killed."""
    th.use_deterministic_algorithms(True)
    if kill_at is not None:
        save = callbacks.CheckpointCallback.save

        def save_then_wait(self: callbacks.CheckpointCallback) -> None:
            save(self)
            if self.num_timesteps == kill_at:
                print(f"{CHECKPOINT_LINE}{kill_at}", flush=True)
                sys.stdin.read()  # the parent holds stdin open and kills this process

        callbacks.CheckpointCallback.save = save_then_wait  # type: ignore[method-assign]
    train = [make_tile("village", TILE_PX, seed) for seed in (1, 2)]
    val = [make_tile("village", TILE_PX, 3)]
    result = train_agent(train, val, resume_params(), out / "agent.zip", out / "ckpt")
    rows = [{k: v for k, v in row.items() if k != "wall_s"} for row in result.history]
    (out / "history.json").write_text(json.dumps({"history": rows,
                                                  "resumed_from": result.resumed_from}))


def _start(out: Path, kill_at: int | None) -> subprocess.Popen[str]:
    args = [sys.executable, __file__, str(out)] + ([] if kill_at is None else [str(kill_at)])
    root = Path(__file__).resolve().parents[1]  # this checkout's floodrl, not an installed one
    path = os.pathsep.join(p for p in (str(root), os.environ.get("PYTHONPATH", "")) if p)
    env = {**os.environ, "PYTHONHASHSEED": "0", "PYTHONPATH": path}
    return subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
                            env=env, cwd=root)


def _finish(proc: subprocess.Popen[str], timeout: float = 600) -> None:
    stdout, _ = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, stdout


def _kill_after_checkpoint(out: Path, step: int) -> None:
    proc = _start(out, step)
    assert proc.stdout is not None
    for line in proc.stdout:  # blocks until the child reports (or exits)
        if line.startswith(CHECKPOINT_LINE):
            proc.send_signal(signal.SIGKILL)
            break
    proc.wait(timeout=60)
    assert proc.returncode == -signal.SIGKILL, f"no checkpoint at {step}"


def _weights(zip_path: Path) -> dict[str, Any]:
    """Policy tensors and optimiser state in an SB3 zip, read without unpickling code."""
    with zipfile.ZipFile(zip_path) as archive:
        return {name: th.load(io.BytesIO(archive.read(name)), weights_only=True)
                for name in ("policy.pth", "policy.optimizer.pth")}


def _assert_identical(a: Any, b: Any, where: str) -> None:
    if isinstance(a, th.Tensor):
        assert isinstance(b, th.Tensor) and a.dtype == b.dtype and a.shape == b.shape, where
        assert a.numpy().tobytes() == b.numpy().tobytes(), where
    elif isinstance(a, dict):
        assert isinstance(b, dict) and list(a) == list(b), where
        for key in a:
            _assert_identical(a[key], b[key], f"{where}/{key}")
    elif isinstance(a, list | tuple):
        assert isinstance(b, list | tuple) and len(a) == len(b), where
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _assert_identical(x, y, f"{where}/{i}")
    else:
        assert a == b, where


def test_a_torn_checkpoint_is_not_resumed(tmp_path: Path) -> None:
    """state.json commits a checkpoint: a file changed after it (a kill between two writes)
    makes the run start afresh, which, being deterministic, ends as a resume would."""
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    (ckpt / MODEL_FILE).write_bytes(b"model of step 64")
    (ckpt / RESUME_FILE).write_bytes(b"run state of step 64")
    state = {"fingerprint": "f", "resume": {}, "files": digests(ckpt, (MODEL_FILE, RESUME_FILE))}
    (ckpt / STATE_FILE).write_text(json.dumps(state))
    assert load_state(ckpt, "f") == state
    assert load_state(ckpt, "other") is None and not ckpt.exists()  # another configuration
    ckpt.mkdir()
    (ckpt / MODEL_FILE).write_bytes(b"model of step 96")  # written, then killed
    (ckpt / RESUME_FILE).write_bytes(b"run state of step 64")
    (ckpt / STATE_FILE).write_text(json.dumps(state))
    assert load_state(ckpt, "f") is None and not ckpt.exists()


@pytest.fixture(scope="module")
def uninterrupted(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("uninterrupted")
    _finish(_start(out, None))
    return out


@pytest.mark.slow
@pytest.mark.parametrize("kill_at", [ROLLOUT, 3 * ROLLOUT])
def test_a_run_killed_at_a_checkpoint_resumes_to_the_same_model(
        uninterrupted: Path, tmp_path: Path, kill_at: int) -> None:
    # 32: before the first validation and inside the critic warm-up; 96: after a validation,
    # a kept best model and the end of the warm-up.
    _kill_after_checkpoint(tmp_path, kill_at)
    state = json.loads((tmp_path / "ckpt" / STATE_FILE).read_text())
    assert state["num_timesteps"] == kill_at and not (tmp_path / "agent.zip").exists()
    _finish(_start(tmp_path, None))
    resumed = json.loads((tmp_path / "history.json").read_text())
    expected = json.loads((uninterrupted / "history.json").read_text())
    assert resumed["resumed_from"] == kill_at and expected["resumed_from"] == 0
    assert [row["step"] for row in expected["history"]] == [64.0, 128.0, 160.0]
    assert resumed["history"] == expected["history"]
    for name in (f"ckpt/{MODEL_FILE}", "agent.zip"):  # the final model and the kept one
        _assert_identical(_weights(tmp_path / name), _weights(uninterrupted / name), name)
    with np.load(tmp_path / "ckpt" / RESUME_FILE, allow_pickle=False) as got, \
            np.load(uninterrupted / "ckpt" / RESUME_FILE, allow_pickle=False) as want:
        assert got.files == want.files
        for key in want.files:  # generators, environments, normaliser at the end
            np.testing.assert_array_equal(got[key], want[key], err_msg=key)


if __name__ == "__main__":
    run_training(Path(sys.argv[1]), int(sys.argv[2]) if len(sys.argv) > 2 else None)
