"""Data-parallel training: two CPU processes (gloo) under torchrun keep identical weights."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch
from safetensors.torch import load_file

sys.path.insert(0, str(Path(__file__).resolve().parent))
from policy_fixtures import write_synthetic_shards  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
_WORKER = '''
import os, sys
from safetensors.torch import save_file
from pandora_policy.policy import PolicyConfig
from pandora_policy.train import TrainConfig, train

cfg = TrainConfig(dataset=sys.argv[1], out=sys.argv[2], epochs=2, batch_size=4, max_steps=6,
                  val_fraction=0.0, threads=1, device="cpu", log_every=1)
pcfg = PolicyConfig(down_dims=(16, 32), cond_embed_dim=16, step_embed_dim=16)
s = train(cfg, pcfg, progress=False)
state = {k: v.contiguous() for k, v in s["policy"].state_dict().items()}
save_file(state, os.path.join(sys.argv[3], "rank%s.safetensors" % os.environ["RANK"]))
print("rank", os.environ["RANK"], "steps", s["steps"], "windows", s["train_windows"])
'''


@pytest.mark.slow
def test_two_gloo_processes_keep_identical_weights(tmp_path: Path) -> None:
    shards = write_synthetic_shards(tmp_path / "shards", 2, 20)
    script = tmp_path / "worker.py"
    script.write_text(_WORKER)
    run = tmp_path / "run"
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           str(script), str(shards), str(run), str(tmp_path)]
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    w0 = load_file(str(tmp_path / "rank0.safetensors"))
    w1 = load_file(str(tmp_path / "rank1.safetensors"))
    assert w0.keys() == w1.keys()
    for k in w0:
        assert torch.equal(w0[k], w1[k]), k
    from pandora_policy.policy import load_policy

    saved = load_policy(run, use_ema=False).state_dict()
    assert all(torch.equal(saved[k], w0[k]) for k in w0)  # rank 0 wrote the checkpoint
    cfg = json.loads((run / "config.json").read_text())
    assert cfg["train"]["world_size"] == 2
    log = json.loads((run / "log.json").read_text())
    assert log["steps"][-1]["step"] == 6
    assert "steps 6" in proc.stdout
