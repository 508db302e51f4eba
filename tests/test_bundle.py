"""One-file checkpoints: `nolo export` round trips (zip and safetensors forms), every loader of a
run folder takes a bundle, embedded encoder weights, version and damage errors, no pickle."""

from __future__ import annotations

import json
import shutil
import zipfile

import numpy as np
import pytest
import torch

from nolo.data.dataset import Dataset
from nolo.serving.policy import NoloPolicy
from nolo.training.bundle import BUNDLE_VERSION, BundleError, export_bundle, from_pretrained, read_metadata
from nolo.training.checkpoint import read_config
from tests.helpers.tiny_runs import make_tiny_run

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return make_tiny_run(tmp_path_factory, "train.labels=ground_truth")


@pytest.fixture(autouse=True)
def cache(tmp_path, monkeypatch):
    monkeypatch.setenv("NOLO_CACHE", str(tmp_path / "cache"))


def actions(policy, frames, goal, n=20):
    policy.reset(frames, goal, seed=4)
    return [policy.act(f) for f in frames[:n]]


@pytest.mark.parametrize("name", ["model.nolo", "model.safetensors"])
def test_bundle_round_trip(run, tmp_path, name):
    root, run_dir = run
    frames = Dataset(root).scenes()[0].frames()
    out = tmp_path / name
    meta = export_bundle(run_dir, out)
    assert meta["bundle_version"] == BUNDLE_VERSION and meta["config"] == json.loads((run_dir / "config.json").read_text())
    assert meta["encoders"]["goal"]["name"] == "random" and len(meta["encoders"]["goal"]["fingerprint"]) == 64
    assert meta["label_backend"] == "dis" and meta["labels"] == "ground_truth" and meta["step"] == 2
    if name.endswith(".nolo"):
        with zipfile.ZipFile(out) as z:
            assert sorted(z.namelist()) == ["model.safetensors", "nolo.json"]
    assert read_metadata(out)["weights_fingerprint"] == meta["weights_fingerprint"]
    assert read_config(out).to_dict() == read_config(run_dir).to_dict()
    want = actions(NoloPolicy(run_dir), frames, frames[-1])
    assert actions(NoloPolicy(out), frames, frames[-1]) == want
    assert actions(from_pretrained(out), frames, frames[-1]) == want
    # what nolo eval builds from -m x=nolo:run_dir=model.nolo
    from nolo.evaluation.policies import labels_for, make_policy

    spec = {"kind": "nolo", "run_dir": str(out)}
    assert labels_for(spec) == "ground_truth"
    assert actions(make_policy(spec), frames, frames[-1]) == want


def test_embedded_encoder_weights_travel_with_the_bundle(run, tmp_path):
    from safetensors.torch import save_file

    from nolo.model.encoders import build_encoder

    root, run_dir = run
    frames = Dataset(root).scenes()[0].frames()
    moved = tmp_path / "run"
    shutil.copytree(run_dir, moved)
    sd = {k: v * 1.1 for k, v in build_encoder("random").backbone.state_dict().items()}
    weights = tmp_path / "goal_enc.safetensors"
    save_file(sd, str(weights))
    cfg = json.loads((moved / "config.json").read_text())
    cfg["model"]["goal_weights"] = str(weights)
    (moved / "config.json").write_text(json.dumps(cfg))
    want = actions(NoloPolicy(moved, epsilon=1.0), frames, frames[20])
    out = tmp_path / "m.nolo"
    meta = export_bundle(moved, out)
    assert meta["encoders"]["goal"]["embedded"]
    weights.unlink()  # the training machine's file is gone: the bundle carries it
    assert actions(from_pretrained(out, epsilon=1.0), frames, frames[20]) == want
    single = tmp_path / "m.safetensors"
    save_file(sd, str(weights))
    export_bundle(moved, single)
    weights.unlink()
    assert actions(NoloPolicy(single, epsilon=1.0), frames, frames[20]) == want


def test_bad_bundles_are_one_line_errors(run, tmp_path):
    _, run_dir = run
    out = tmp_path / "m.nolo"
    export_bundle(run_dir, out)
    newer = tmp_path / "newer.nolo"
    with zipfile.ZipFile(out) as z, zipfile.ZipFile(newer, "w") as w:
        meta = json.loads(z.read("nolo.json"))
        meta["bundle_version"] = BUNDLE_VERSION + 1
        w.writestr("nolo.json", json.dumps(meta))
        w.writestr("model.safetensors", z.read("model.safetensors"))
    with pytest.raises(BundleError, match="upgrade nolo"):
        NoloPolicy(newer)
    damaged = tmp_path / "damaged.nolo"
    with zipfile.ZipFile(out) as z, zipfile.ZipFile(damaged, "w") as w:
        w.writestr("nolo.json", z.read("nolo.json"))
        data = bytearray(z.read("model.safetensors"))
        data[-5] ^= 0xFF
        w.writestr("model.safetensors", bytes(data))
    with pytest.raises(BundleError, match="damaged"):
        read_config(damaged)
    junk = tmp_path / "junk.nolo"
    junk.write_bytes(np.random.default_rng(0).bytes(1000))
    with pytest.raises(BundleError, match="not a nolo bundle") as err:
        NoloPolicy(junk)
    assert "\n" not in str(err.value)
    with pytest.raises(BundleError, match="no such bundle"):
        from_pretrained(tmp_path / "missing.nolo")


def test_export_and_serve_commands(run, tmp_path):
    from typer.testing import CliRunner

    from nolo.cli import app
    from nolo.client import PolicyClient
    from nolo.serving.server import PolicyServer, ServerThread, policy_factory

    root, run_dir = run
    out = tmp_path / "cli.nolo"
    res = CliRunner().invoke(app, ["export", str(run_dir), str(out)])
    assert res.exit_code == 0, res.output
    assert "nolo bundle v1" in res.output and out.is_file()
    res = CliRunner().invoke(app, ["export", str(tmp_path / "nope"), str(tmp_path / "x.nolo")])
    assert res.exit_code == 2 and "error:" in res.output
    frames = Dataset(root).scenes()[0].frames()
    factory, name = policy_factory(str(out))
    with ServerThread(PolicyServer(factory, name=name)) as url:
        client = PolicyClient(url)
        assert actions(client, frames, frames[-1]) == actions(NoloPolicy(run_dir), frames, frames[-1])
