"""Two-process data-parallel training with torchrun and the gloo backend (CPU)."""

import json
import subprocess
import sys

import pytest

from tests.helpers.tiny_runs import TINY_OVERRIDES, make_tiny_dataset

SCRIPT = """
import hashlib, json, os, sys
import torch
torch.set_num_threads(1)
from nolo.training import Trainer, make_config
cfg = make_config("cpu", sys.argv[3])
trainer = Trainer(cfg, sys.argv[1], sys.argv[2])
result = trainer.run()
digest = hashlib.sha1(b"".join(p.detach().numpy().tobytes() for p in trainer.model.parameters())).hexdigest()
with open(os.path.join(sys.argv[2], f"digest{trainer.rank}.json"), "w") as f:
    json.dump({"digest": digest, "step": result["step"]}, f)
"""


@pytest.mark.slow
def test_two_process_gloo_training_keeps_replicas_identical(tmp_path):
    root = make_tiny_dataset(tmp_path / "data", n_scenes=2, num_frames=40)
    script = tmp_path / "ddp_train.py"
    script.write_text(SCRIPT)
    run = tmp_path / "run"
    overrides = TINY_OVERRIDES + " train.labels=ground_truth train.steps=3 train.device=cpu"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           str(script), str(root), str(run), overrides]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stderr[-3000:]
    d0 = json.loads((run / "digest0.json").read_text())
    d1 = json.loads((run / "digest1.json").read_text())
    assert d0["step"] == d1["step"] == 3
    assert d0["digest"] == d1["digest"]  # gradients were averaged: both replicas took the same updates
    ckpt = run / "checkpoint"
    assert (ckpt / "rank0.json").is_file() and (ckpt / "rank1.json").is_file()
    assert json.loads((ckpt / "state.json").read_text())["world_size"] == 2
    r0 = json.loads((ckpt / "rank0.json").read_text())["sampler"]
    r1 = json.loads((ckpt / "rank1.json").read_text())["sampler"]
    assert r0 != r1  # each process draws its own share of the data
