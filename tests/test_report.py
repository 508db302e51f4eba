"""evaluate() end to end on a tiny collected dataset (random x 2 seeds, topological, a tiny
trained NOLO run) and the results folder it writes: tables, JSON, charts, maps, videos, index.html."""

import csv
import json
import shutil
import subprocess
from html.parser import HTMLParser

import numpy as np
import pytest

from nolo.evaluation import evaluate, read_results
from nolo.evaluation.report import write_report
from tests.helpers.tiny_runs import TINY_OVERRIDES

STEPS = 20


def tiny_untrained_run(run_dir):
    """A run folder holding a tiny untrained VN-Bert, written the way nolo.training writes one."""
    import torch

    from nolo.training import make_config
    from nolo.training.checkpoint import save_checkpoint, write_config
    from nolo.training.trainer import build_model

    torch.manual_seed(0)
    cfg = make_config("cpu", TINY_OVERRIDES + " train.labels=ground_truth")
    model = build_model(cfg, pretrained=False)
    run_dir.mkdir(parents=True)
    write_config(run_dir, cfg)
    save_checkpoint(run_dir, model, torch.optim.AdamW(model.parameters()), {"step": 0})
    return run_dir


@pytest.fixture(scope="module")
def evaluated(sim, tmp_path_factory):
    from nolo.data.collect import CollectConfig, collect_scene
    from nolo.simulator.scenes import generate_scene
    root = tmp_path_factory.mktemp("ds")
    collect_scene(sim, generate_scene("apartments", 1, 1), root,
                  CollectConfig(num_frames=120, rollouts=1, goal_views=2, episodes_per_goal=2))
    run_dir = tiny_untrained_run(tmp_path_factory.mktemp("run") / "nolo")
    methods = {
        "random": [{"kind": "random", "seed": 0}, {"kind": "random", "seed": 1}],
        "topological": {"kind": "topological", "labels": "ground_truth"},
        "nolo": {"kind": "nolo", "run_dir": run_dir},
    }
    out = tmp_path_factory.mktemp("out")
    summary = evaluate(root, methods, out, splits=["train"], max_steps=STEPS, max_episodes=2, maps=4,
                       show_progress=False, sim=sim)
    return root, out, summary


def test_evaluate_runs_every_method_and_seed(evaluated):
    root, out, summary = evaluated
    recs = read_results(out / "results.jsonl")
    assert summary["episodes"] == len(recs) == (2 + 1 + 1) * 2 * 2  # (seeds x methods) x protocols x episodes
    assert {(r["method"], r["seed"]) for r in recs} == {("random", 0), ("random", 1), ("topological", 0), ("nolo", 0)}
    made = json.loads((out / "evaluation.json").read_text())
    assert made["episodes"] == len(recs) and made["max_steps"] == STEPS and len(made["methods"]["random"]) == 2
    nolo = [r for r in recs if r["method"] == "nolo"]
    assert all(r["labels"] == "ground_truth" and 1 <= r["tl"] <= STEPS for r in nolo)
    with pytest.raises(ValueError, match="no scene of split 'unseen_room'"):
        evaluate(root, {"random": {"kind": "random"}}, out, splits=["unseen_room"])
    with pytest.raises(ValueError, match="unknown protocol"):
        evaluate(root, {"random": {"kind": "random"}}, out, splits=["train"], protocol="any")


def _means(recs, method, metric):
    """Mean over seeds of the per-seed split means (one scene here)."""
    seeds = sorted({r["seed"] for r in recs if r["method"] == method})
    per_seed = [np.mean([r[metric] for r in recs if r["method"] == method and r["seed"] == s]) for s in seeds]
    return float(np.mean(per_seed)), float(np.std(per_seed))


def test_tables_hold_the_numbers_of_the_results_file(evaluated):
    _, out, _ = evaluated
    recs = read_results(out / "results.jsonl")
    for protocol in ("random", "trajectory"):
        setting = out / f"{protocol}-visible-{STEPS}"
        sub = [r for r in recs if r["protocol"] == protocol]
        with (setting / "comparison.csv").open() as f:
            rows = list(csv.reader(f))
        header, body = rows[0], {r[0]: r for r in rows[1:]}
        assert header[:5] == ["Method", "apartments/train SR(%)", "apartments/train SPL(%)", "apartments/train TL",
                              "apartments/train NE"]
        assert set(body) == {"random", "topological", "nolo"}
        for method in body:
            for col, metric, scale in ((1, "sr", 100), (2, "spl", 100), (3, "tl", 1), (4, "ne", 1)):
                assert float(body[method][col]) == pytest.approx(scale * _means(sub, method, metric)[0], abs=0.006)
        ablation = (setting / "ablation.md").read_text()
        mean, std = _means(sub, "random", "tl")
        assert f"{mean:.2f} ± {std:.2f}" in ablation and "| random | 2 |" in ablation
        assert (setting / "comparison.md").read_text().startswith("| Method |")
        for png in ("sr.png", "spl.png"):
            assert (setting / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        maps = sorted((setting / "maps").glob("*.png"))
        assert len(maps) == 4 and all(m.stat().st_size > 10_000 for m in maps)
    data = json.loads((out / "results.json").read_text())
    assert len(data["episodes"]) == len(recs) and set(data["settings"]) == {f"random-visible-{STEPS}", f"trajectory-visible-{STEPS}"}
    per_split = data["settings"][f"random-visible-{STEPS}"]["per_split"]
    assert {r["method"] for r in per_split} == {"random", "topological", "nolo"}


class _Refs(HTMLParser):
    def __init__(self):
        super().__init__()
        self.refs, self.tables, self.wrapped, self._last = [], 0, 0, None

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        self.tables += tag == "table"
        self.wrapped += tag == "table" and self._last == ("div", "table-wrap")
        self._last = (tag, a.get("class"))
        if tag in ("img", "a", "video") and (a.get("src") or a.get("href")):
            self.refs.append(a.get("src") or a.get("href"))


def test_index_html_links_everything(evaluated):
    _, out, _ = evaluated
    page = (out / "index.html").read_text()
    p = _Refs()
    p.feed(page)
    assert p.tables == 4  # two tables per setting
    # a table wider than the page scrolls inside its own box
    assert p.wrapped == p.tables and ".table-wrap{max-width:100%;overflow-x:auto" in page
    assert len([r for r in p.refs if r.endswith(".png")]) == 2 * (2 + 4)
    assert len([r for r in p.refs if r.endswith(".mp4")]) == 2  # one video per setting (the default)
    for ref in p.refs:
        assert (out / ref).is_file(), ref


def test_sample_episode_video_shows_the_view_beside_the_map(evaluated, sim):
    import cv2

    from nolo.data.video import read_video
    from nolo.evaluation.report import CAPTION_HEIGHT, VIDEO_HEIGHT, sample_episodes
    from nolo.simulator.protocol import Pose
    from nolo.simulator.scenes import scene_from_id
    from nolo.simulator.topdown import map_image

    _, out, _ = evaluated
    recs = read_results(out / "results.jsonl")
    for protocol in ("random", "trajectory"):
        rec = sample_episodes([r for r in recs if r["protocol"] == protocol], 1)[0]  # the one with a video
        video = out / f"{protocol}-visible-{STEPS}" / "videos" / f"{rec['episode_id']}__{rec['method']}-s{rec['seed']}.mp4"
        assert sorted(video.parent.iterdir()) == [video]
        frames = read_video(video)
        spec = scene_from_id(rec["scene_id"])
        # one frame per pose: the view (VIDEO_HEIGHT square) and the map side by side, the caption below
        assert frames.shape == (len(rec["path"]), VIDEO_HEIGHT + CAPTION_HEIGHT,
                                VIDEO_HEIGHT + map_image(spec).rgb.shape[1], 3)
        sim.load_scene(spec)
        for k in (0, -1):  # the views are what the simulator (the dataset's settings: 96 px) shows at the pose
            view = cv2.resize(sim.reset(Pose(*rec["path"][k])).frame, (VIDEO_HEIGHT,) * 2, interpolation=cv2.INTER_LINEAR)
            assert np.abs(frames[k, :VIDEO_HEIGHT, :VIDEO_HEIGHT].astype(int) - view).mean() < 4


def test_long_episodes_are_shown_at_evenly_spaced_poses():
    from nolo.evaluation.report import VIDEO_MAX_FRAMES, _frame_indices

    assert list(_frame_indices(5)) == [0, 1, 2, 3, 4]
    shown = _frame_indices(3 * VIDEO_MAX_FRAMES)
    assert len(shown) == VIDEO_MAX_FRAMES and shown[0] == 0 and shown[-1] == 3 * VIDEO_MAX_FRAMES - 1


def test_a_video_that_cannot_be_encoded_is_left_out_with_a_warning(evaluated, tmp_path, monkeypatch):
    import av

    import nolo.data.video

    def no_encoder(*args, **kwargs):
        raise av.codec.codec.UnknownCodecError("libx264")

    monkeypatch.setattr(nolo.data.video, "write_video", no_encoder)
    root, out, _ = evaluated
    with pytest.warns(UserWarning, match="cannot encode H.264"):
        index = write_report(read_results(out / "results.jsonl"), tmp_path, dataset_root=root, maps=0)
    assert not list(tmp_path.glob("*/videos/*.mp4")) and "<video" not in index.read_text()


def test_report_refuses_empty_or_foreign_records(tmp_path):
    with pytest.raises(ValueError, match="no episode results"):
        write_report([], tmp_path)
    with pytest.raises(ValueError, match="lack"):
        write_report([{"method": "m"}], tmp_path)


CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.mark.skipif(CHROMIUM is None, reason="needs Debian's chromium (apt-get install -y chromium)")
def test_page_renders_in_headless_chromium(evaluated, tmp_path):
    _, out, _ = evaluated
    shot = tmp_path / "page.png"
    proc = subprocess.run(
        [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars", f"--screenshot={shot}",
         "--window-size=1400,2400", (out / "index.html").as_uri()],
        capture_output=True, timeout=120,
    )
    assert proc.returncode == 0 and shot.is_file(), proc.stderr.decode()[-2000:]
    import imageio.v3 as iio

    img = np.asarray(iio.imread(shot))[..., :3]
    assert img.shape[:2] == (2400, 1400)
    # the page drew something: tables, charts and maps make many distinct colours, not a blank page
    assert len(np.unique(img.reshape(-1, 3)[::97], axis=0)) > 50
