"""Training runs side by side (nolo/training/jobs.py): same weights as one after another, resume, errors."""


import pytest
from safetensors.torch import load_file

from nolo.training.jobs import TrainJob, finished, train_runs
from tests.helpers.tiny_runs import TINY_OVERRIDES, make_tiny_dataset


def _jobs(root, out, steps=2):
    over = (TINY_OVERRIDES + f" train.labels=ground_truth train.steps={steps} train.checkpoint_every=2").split()
    return [TrainJob(f"seed {s}", root, out / f"s{s}", "cpu", [*over, f"train.seed={s}"]) for s in (0, 1)]


def _weights(run):
    return load_file(str(run / "checkpoint" / "model.safetensors"))


def test_side_by_side_equals_one_after_another_and_resumes(tmp_path):
    root = make_tiny_dataset(tmp_path / "ds", n_scenes=2, num_frames=40)
    logs = []
    parallel = train_runs(_jobs(root, tmp_path / "par"), workers=2, log=logs.append)
    serial = train_runs(_jobs(root, tmp_path / "ser"), workers=1, log=logs.append)
    assert [r["step"] for r in parallel] == [2, 2] and any("2 at a time" in m for m in logs)
    assert [[h["total"] for h in r["history"]] for r in parallel] == [[h["total"] for h in r["history"]] for r in serial]
    for s in ("s0", "s1"):
        a, b = _weights(tmp_path / "par" / s), _weights(tmp_path / "ser" / s)
        assert a.keys() == b.keys() and all((a[k] == b[k]).all() for k in a)
    # finished runs are recognised and not started again
    jobs = _jobs(root, tmp_path / "par")
    assert all(finished(j) for j in jobs)
    logs.clear()
    again = train_runs(jobs, workers=2, log=logs.append)
    assert [r["step"] for r in again] == [2, 2] and any("2 of 2 runs already trained" in m for m in logs)
    # a longer run is not finished: it continues from its checkpoint
    assert not finished(_jobs(root, tmp_path / "par", steps=4)[0])


def test_a_failing_run_raises_its_error(tmp_path):
    root = make_tiny_dataset(tmp_path / "ds", n_scenes=2, num_frames=40)
    jobs = _jobs(root, tmp_path / "runs")
    jobs[1].overrides.append("train.labels=no_such_labels")
    with pytest.raises(Exception, match="no_such_labels"):
        train_runs(jobs, workers=2, log=lambda m: None)
    with pytest.raises(ValueError, match="workers"):
        train_runs(jobs, workers=0)
