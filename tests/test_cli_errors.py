"""Issue 21: every bad input and fault gets a one-line answer before any work; nothing is silently wrong.

One test per kind of fault, parametrised over the commands it applies to. Each asserts the exit
code, the one line, and that nothing was written or changed. Inputs are tiny and made here.
"""

from __future__ import annotations

import json
import os

import av
import numpy as np
import pytest
from typer.testing import CliRunner

from nolo.cli import app
from nolo.data.video import VideoError, read_video, write_video
from nolo.fileio import write_json, write_npz

runner = CliRunner()


# ----------------------------------------------------------------------------- helpers


def invoke(args):
    result = runner.invoke(app, [str(a) for a in args])
    lines = [line for line in result.output.strip().splitlines() if line.strip()]
    return result.exit_code, lines, result.output


def assert_one_line_error(args, code=2, match=None):
    exit_code, lines, output = invoke(args)
    assert exit_code == code, (args, output)
    errors = [line for line in lines if line.startswith("error: ")]
    assert len(errors) == 1 and (code != 2 or len(lines) == 1), (args, output)
    if match is not None:
        assert match in errors[0], (args, errors[0])
    return errors[0]


def snapshot(root):
    """Every file under root with its bytes: to show that nothing was written or changed."""
    out = {}
    for dirpath, _, files in os.walk(root):
        for f in files:
            p = os.path.join(dirpath, f)
            with open(p, "rb") as fh:
                out[os.path.relpath(p, root)] = fh.read()
    return out


def noise_frames(n=20, size=64, seed=0):
    return np.random.default_rng(seed).integers(0, 255, (n, size, size, 3), dtype=np.uint8)


def fake_scene(root, scene_id, frames, split="train", family="apartments", video=True):
    d = root / scene_id
    d.mkdir(parents=True)
    if video:
        write_video(d / "context.mp4", frames)
    else:
        (d / "context.mp4").write_bytes(b"not a video at all")
    n = len(frames)
    write_json(d / "meta.json", {"format_version": 1, "scene_id": scene_id, "family": family, "split": split,
                                 "num_frames": n, "objects": []})
    write_npz(d / "trajectory.npz", actions=np.zeros(n - 1, np.int64), collisions=np.zeros(n - 1, bool),
              poses=np.zeros((n, 3)), visible_pixels=np.zeros((n, 0)), distances=np.zeros((n, 0)))
    write_json(d / "goals.json", [])
    write_json(d / "episodes.json", {"random": [], "trajectory": []})
    return d


@pytest.fixture(scope="module")
def videos(tmp_path_factory):
    root = tmp_path_factory.mktemp("videos")
    frames = noise_frames(30)
    # moov atom first (faststart): the header survives when the tail of the file is cut off
    whole = root / "whole.mp4"
    c = av.open(str(whole), "w", options={"movflags": "faststart"})
    s = c.add_stream("libx264", rate=30)
    s.width = s.height = 64
    s.pix_fmt = "yuv420p"
    for f in frames:
        for p in s.encode(av.VideoFrame.from_ndarray(f, format="rgb24")):
            c.mux(p)
    for p in s.encode():
        c.mux(p)
    c.close()
    data = whole.read_bytes()
    (root / "truncated.mp4").write_bytes(data[: len(data) // 2])
    write_video(root / "noise.mp4", frames)
    write_video(root / "still.mp4", np.repeat(frames[:1], 20, axis=0))
    return root


@pytest.fixture(scope="module")
def test_dataset(tmp_path_factory):
    """A dataset folder with one test-split scene (no episodes) labelled 'dis'."""
    root = tmp_path_factory.mktemp("ds")
    d = fake_scene(root, "apartments-t13-l1", noise_frames(12), split="unseen_room")
    write_json(d / "labels" / "dis.json", {"name": "dis", "actions": [0] * 11, "confidence": [1.0] * 11,
                                           "static": [0] * 11, "info": {}})
    return root


@pytest.fixture(scope="module")
def damaged_run(tmp_path_factory):
    """A training run folder whose model.safetensors was cut in half."""
    from safetensors.torch import save_file

    from nolo.training.checkpoint import write_config
    from nolo.training.config import make_config

    run = tmp_path_factory.mktemp("run")
    write_config(run, make_config("cpu"))
    ckpt = run / "checkpoint"
    ckpt.mkdir()
    import torch

    save_file({"w": torch.zeros(1000)}, str(ckpt / "model.safetensors"))
    data = (ckpt / "model.safetensors").read_bytes()
    (ckpt / "model.safetensors").write_bytes(data[: len(data) // 2])
    write_json(ckpt / "state.json", {"step": 1})
    return run


# ----------------------------------------------------------------------------- 1. silently wrong results


def test_truncated_video_is_an_error_in_the_one_reader_and_everything_above_it(videos, tmp_path):
    with pytest.raises(VideoError, match="decoded 12 of the 30 frames"):
        read_video(videos / "truncated.mp4")
    assert len(read_video(videos / "whole.mp4")) == 30
    from nolo.serving.policy import load_video

    with pytest.raises(ValueError, match="truncated"):
        load_video(videos / "truncated.mp4")  # what NoloPolicy.reset(path) reads through
    video = tmp_path / "cut.mp4"
    video.write_bytes((videos / "truncated.mp4").read_bytes())
    assert_one_line_error(["label", video], match="truncated")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cut.mp4"]


@pytest.mark.parametrize("name", ["noise.mp4", "still.mp4"])
def test_noise_or_still_video_reports_a_failed_calibration(videos, tmp_path, name):
    video = tmp_path / name
    video.write_bytes((videos / name).read_bytes())
    assert_one_line_error(["label", video], match="self-calibration failed")
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]
    from nolo.labeling import CalibrationWarning, label_video

    with pytest.warns(CalibrationWarning):
        labels = label_video(video)
    assert labels.info["calibrated"] is False


def test_folder_of_loose_videos_or_empty_folder_is_not_labelled(videos, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    assert_one_line_error(["label", empty], match="nothing to label")
    loose = tmp_path / "loose"
    loose.mkdir()
    (loose / "a.mp4").write_bytes((videos / "noise.mp4").read_bytes())
    before = snapshot(loose)
    assert_one_line_error(["label", loose], match="label each video file by name")
    assert snapshot(loose) == before
    assert_one_line_error(["info", empty], match="no scene folders")


# ----------------------------------------------------------------------------- 2. unchecked numbers


NUMBERS = [
    (["label", "{video}", "--width", "0"], "--width"),
    (["label", "{video}", "--width", "-5"], "--width"),
    (["label", "{video}", "--width", "1"], "--width"),
    (["label", "{video}", "--width", "2"], "--width"),
    (["label", "{video}", "--width", "10000"], "--width"),
    (["label", "{video}", "--width", "500"], "wider than the video"),
    (["collect", "--out", "{out}", "--limit", "0"], "--limit"),
    (["collect", "--out", "{out}", "--limit", "-1"], "--limit"),
    (["collect", "--out", "{out}", "--workers", "-3"], "--workers"),
    (["collect", "--out", "{out}", "--resolution", "0"], "--resolution"),
    (["collect", "--out", "{out}", "--resolution", "100000"], "--resolution"),
    (["collect", "--out", "{out}", "--frames", "0"], "--frames"),
    (["collect", "--out", "{out}", "--frames", "-10"], "--frames"),
    (["collect", "--out", "{out}", "--rollouts", "0"], "--rollouts"),
    (["collect", "--out", "{out}", "--episodes", "-1"], "--episodes"),
    (["collect", "--out", "{out}", "--seed", "-1"], "--seed"),
    (["eval", "{data}", "--out", "{out}", "-m", "r=random", "--max-episodes", "0"], "--max-episodes"),
    (["eval", "{data}", "--out", "{out}", "-m", "r=random", "--max-steps", "0"], "--max-steps"),
    (["eval", "{data}", "--out", "{out}", "-m", "r=random", "--workers", "-3"], "--workers"),
    (["eval", "{data}", "--out", "{out}", "-m", "r=random", "--held-out"], "--held-out needs --max-episodes"),
    (["benchmark", "{data}", "--out", "{out}", "--seeds", "0"], "--seeds"),
    (["benchmark", "{data}", "--out", "{out}", "--max-episodes", "0"], "--max-episodes"),
    (["benchmark", "{data}", "--out", "{out}", "--train-jobs", "-1"], "--train-jobs"),
    (["demo", "--out", "{out}", "--train-steps", "0"], "--train-steps"),
    (["demo", "--out", "{out}", "--workers", "-1"], "--workers"),
]


@pytest.mark.parametrize("args,match", NUMBERS, ids=[" ".join(a[:1] + a[-2:]) for a, _ in NUMBERS])
def test_numbers_out_of_range_are_refused_before_work(videos, test_dataset, tmp_path, args, match):
    video = tmp_path / "v.mp4"
    video.write_bytes((videos / "noise.mp4").read_bytes())
    out = tmp_path / "out"
    before = snapshot(test_dataset)
    args = [a.format(video=video, out=out, data=test_dataset) for a in args]
    assert_one_line_error(args, match=match)
    assert not out.exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.mp4"]
    assert snapshot(test_dataset) == before


# ----------------------------------------------------------------------------- 3. output places that cannot be written


OUTPUTS = [
    ["collect", "--out", "{out}", "--limit", "1"],
    ["eval", "{data}", "--out", "{out}", "-m", "r=random"],
    ["benchmark", "{data}", "--out", "{out}"],
    ["demo", "--out", "{out}"],
    ["train", "--data", "{data}", "--run", "{out}"],
    ["map", "{scene}", "--out", "{out}"],
]


@pytest.mark.parametrize("where", ["file", "below_file", "read_only"])
@pytest.mark.parametrize("args", OUTPUTS, ids=[a[0] for a in OUTPUTS])
def test_unwritable_output_is_one_line_naming_it(test_dataset, tmp_path, args, where):
    if where == "file":
        out = tmp_path / "taken"
        out.write_text("a file")
    elif where == "below_file":
        (tmp_path / "taken").write_text("a file")
        out = tmp_path / "taken" / "sub"
    else:
        out = "/proc/nolo-cannot-write-here/out"  # /proc takes no new files, even as root
    before = snapshot(test_dataset)
    args = [a.format(out=out, data=test_dataset, scene=test_dataset / "apartments-t13-l1") for a in args]
    line = assert_one_line_error(args)
    assert str(out) in line
    assert snapshot(test_dataset) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ([] if where == "read_only" else ["taken"])


# ----------------------------------------------------------------------------- 4. damaged files


def test_half_written_model_safetensors_is_one_line_in_train_eval_and_nolopolicy(damaged_run, test_dataset, tmp_path):
    before = snapshot(damaged_run)
    assert_one_line_error(["train", "--data", test_dataset, "--run", damaged_run], match="damaged")
    out = tmp_path / "res"
    assert_one_line_error(["eval", test_dataset, "--out", out, "-m", f"n=nolo:run_dir={damaged_run}"], match="damaged")
    assert not out.exists()
    from nolo.serving.policy import NoloPolicy

    with pytest.raises(ValueError, match="damaged weights file"):
        NoloPolicy(damaged_run)
    assert snapshot(damaged_run) == before


def test_unreadable_weights_goal_images_and_frames(videos, tmp_path):
    bad = tmp_path / "raft.pt"
    bad.write_bytes(b"\x00garbage, not a torch file")
    video = tmp_path / "v.mp4"
    video.write_bytes((videos / "noise.mp4").read_bytes())
    assert_one_line_error(["label", video, "--backend", "raft_small", "--weights", bad], match="cannot read weights file")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["raft.pt", "v.mp4"]

    from nolo.serving.policy import load_image, load_video

    not_image = tmp_path / "goal.png"
    not_image.write_text("this is text")
    with pytest.raises(ValueError, match="not a readable image"):
        load_image(not_image)
    empty = tmp_path / "empty.png"
    empty.write_bytes(b"")
    with pytest.raises(ValueError, match="is empty"):
        load_image(empty)
    with pytest.raises(ValueError, match="no pixels"):
        load_image(np.zeros((0, 0, 3), np.uint8))
    with pytest.raises(ValueError, match="mixed sizes"):
        load_video([np.zeros((32, 32, 3), np.uint8), np.zeros((40, 32, 3), np.uint8)])


def test_unopenable_video_in_a_dataset_is_reported_and_the_others_go_on(tmp_path):
    from nolo.labeling import label_dataset

    frames = noise_frames(12)
    fake_scene(tmp_path, "apartments-t01-l1", frames, video=False)
    fake_scene(tmp_path, "apartments-t01-l2", frames)
    code, lines, output = invoke(["label", tmp_path, "--accept-uncalibrated"])
    assert code == 1, output
    errors = [line for line in lines if line.startswith("error: ")]
    assert any("apartments-t01-l1" in e and "context.mp4" in e for e in errors), output
    assert "1 of 2 scenes not labelled: apartments-t01-l1" in errors[-1]
    assert (tmp_path / "apartments-t01-l2" / "labels" / "dis.json").is_file()
    assert not (tmp_path / "apartments-t01-l1" / "labels").exists()
    summary = label_dataset(tmp_path, progress=False, require_calibration=False)
    assert list(summary["failed"]) == ["apartments-t01-l1"] and summary["skipped"] == ["apartments-t01-l2"]


# ----------------------------------------------------------------------------- 5. overwritten or merged without asking


def test_a_second_label_set_of_a_video_does_not_overwrite_the_first(videos, tmp_path):
    video = tmp_path / "walk.mp4"
    video.write_bytes((videos / "noise.mp4").read_bytes())
    code, _, output = invoke(["label", video, "--accept-uncalibrated"])
    assert code == 0, output
    dis = (tmp_path / "walk.labels.json").read_bytes()
    code, _, output = invoke(["label", video, "--backend", "orb", "--name", "matching", "--accept-uncalibrated"])
    assert code == 0, output
    assert (tmp_path / "walk.labels.json").read_bytes() == dis
    assert json.loads((tmp_path / "walk.matching.labels.json").read_text())["name"] == "matching"
    # labelling again keeps what is there unless --overwrite
    code, _, output = invoke(["label", video, "--accept-uncalibrated"])
    assert code == 0 and "kept" in output and (tmp_path / "walk.labels.json").read_bytes() == dis


@pytest.mark.parametrize("name", ["../../evil", "a/b", ".hidden", "", "x" * 65])
def test_label_set_name_is_a_plain_identifier(videos, test_dataset, tmp_path, name):
    video = tmp_path / "v.mp4"
    video.write_bytes((videos / "noise.mp4").read_bytes())
    before = snapshot(test_dataset.parent)
    assert_one_line_error(["label", test_dataset, "--name", name], match="--name")
    assert_one_line_error(["label", video, "--name", name], match="--name")
    assert snapshot(test_dataset.parent) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["v.mp4"]


def test_one_method_name_with_two_methods_is_refused(test_dataset, tmp_path):
    out = tmp_path / "res"
    assert_one_line_error(["eval", test_dataset, "--out", out, "-m", "a=random", "-m", "a=topological"],
                          match="two different methods")
    assert_one_line_error(["eval", test_dataset, "--out", out, "-m", "a=random:seed=1", "-m", "a=random:seed=1"],
                          match="seed 1 twice")
    assert not out.exists()
    # an existing results folder holding another method under the name is refused, not merged
    out.mkdir()
    rec = {"method": "a", "seed": 1, "spec": {"kind": "random"}, "protocol": "random", "episode_id": "e0",
           "scene_id": "apartments-t13-l1", "success_mode": "visible", "max_steps": 500}
    (out / "results.jsonl").write_text(json.dumps(rec) + "\n")
    before = snapshot(out)
    assert_one_line_error(["eval", test_dataset, "--out", out, "-m", "a=topological"], match="already holds method 'a'")
    assert snapshot(out) == before


def test_report_counts_only_the_seeds_asked_for():
    from nolo.validation import method_seeds

    assert method_seeds({"a": [{"kind": "random"}, {"kind": "random"}], "b": [{"kind": "random", "seed": 7}]}) == {
        ("a", 0), ("a", 1), ("b", 7)}


# ----------------------------------------------------------------------------- 6. errors after side effects


def test_clear_errors_come_before_any_folder_or_file(test_dataset, tmp_path):
    out = tmp_path / "out"
    before = snapshot(test_dataset)
    cases = [
        (["eval", test_dataset, "--out", out, "-m", "a=random:no_such_key=1"], "no argument 'no_such_key'"),
        (["eval", test_dataset, "--out", out, "-m", "a=topological:labels=nope"], "needs labels 'nope'"),
        (["eval", test_dataset, "--out", out, "-m", "a=random", "--split", "nope"], "no scene of split"),
        (["eval", test_dataset, "--out", out, "-m", "a=random", "--scene", "apartments-t01-l9"], "scenes not in"),
        (["train", "--data", test_dataset, "--run", out, "train.labels=nope", "train.split=unseen_room"], "labels 'nope'"),
        (["train", "--data", test_dataset, "--run", out, "train.split=nope"], "no scenes with split='nope'"),
        (["train", "--data", test_dataset, "--run", out, "train.labels=../x", "train.split=unseen_room"], "train.labels"),
        (["label", test_dataset, "--backend", "nope"], "unknown labeling backend"),
        (["label", test_dataset, "--split", "nope"], "no scenes of split"),
        (["train-place", "--data", test_dataset, "--out", out / "p.safetensors", "--image-size", "8"], "--image-size must be in 32..512"),
        (["train-place", "--data", test_dataset, "--out", out / "p.safetensors", "--pixel-size", "40"], "--pixel-size must be a multiple of 16"),
        (["train-place", "--data", test_dataset, "--out", out / "p.safetensors", "--pixel-steps", "-1"], "--pixel-steps must be >= 0"),
        (["train-place", "--data", test_dataset, "--out", out / "p.safetensors", "--free-steps", "-1"], "--free-steps must be >= 0"),
        (["train-object", "--data", test_dataset, "--out", out / "o.safetensors", "--steps", "0"], "--steps must be >= 1"),
        (["train-object", "--data", test_dataset, "--out", out / "o.safetensors", "--split", "nope"], "no nope scenes in"),
        (["train-object", "--data", out / "missing", "--out", out / "o.safetensors"], "dataset folder not found"),
        (["train-object", "--data", test_dataset, "--out", out / "o.safetensors", "--rendered-share", "1.5"],
         "--rendered-share must be in [0, 1]"),
        (["train-object", "--data", test_dataset, "--out", out / "o.safetensors", "--near-views", "-1"], "--near-views must be >= 0"),
    ]
    for args, match in cases:
        assert_one_line_error(args, match=match)
        assert not out.exists(), args
    assert snapshot(test_dataset) == before


# ----------------------------------------------------------------------------- 7. small lies


def test_help_and_messages_say_what_is_true(test_dataset):
    code, _, output = invoke(["info", "--help"])
    assert code == 0 and "frames" in output
    code, lines, output = invoke(["info", test_dataset])
    assert code == 0 and "frames" in lines[0] and lines[1].split()[3] == "12", output
    from nolo.labeling import backend_names

    line = assert_one_line_error(["label", test_dataset, "--backend", "foo"])
    code, _, helptext = invoke(["label", "--help"])
    for name in backend_names():
        assert name in line and name in helptext, name


def test_dead_evaluation_workers_are_one_line_that_says_how_to_resume(tmp_path, monkeypatch):
    import nolo.evaluation
    from nolo.evaluation.scheduling import WorkersDiedError

    out = tmp_path / "results"

    def dies(*args, **kwargs):  # as run_evaluation gives up after its restarts
        raise WorkersDiedError(f"evaluation workers died 3 times (terminated abruptly); the 4 finished episodes are "
                               f"kept in {out / 'results.jsonl'}: run the same command again to resume")

    monkeypatch.setattr(nolo.evaluation, "evaluate", dies)
    line = assert_one_line_error(["eval", tmp_path, "--out", out, "-m", "R=random"], match="workers died 3 times")
    assert "run the same command again to resume" in line and str(out / "results.jsonl") in line
