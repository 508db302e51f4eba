"""A results folder from episode records: the paper's two tables, every number as JSON, bar
charts, top-down maps and videos of sample episodes, and an index.html that shows it all.

Records of different settings (start protocol x success convention x step budget) are never
mixed: each setting gets its own tables and charts.

    <out>/index.html
    <out>/results.json                     every number (per episode, scene, split, seed)
    <out>/<setting>/comparison.md|.csv     methods x splits: SR, SPL, TL, NE (mean over seeds)
    <out>/<setting>/ablation.md|.csv       methods x families: mean +- std over seeds
    <out>/<setting>/sr.png, spl.png        bar charts per method and split (std over seeds)
    <out>/<setting>/maps/<episode>__<method>-s<seed>.png
    <out>/<setting>/videos/<episode>__<method>-s<seed>.mp4   the agent's view beside the map, step by step
"""

from __future__ import annotations

import csv
import html
import io
import math
import os
import warnings
from collections import defaultdict
from pathlib import Path

import numpy as np

from nolo.evaluation.episode import MAX_STEPS
from nolo.evaluation.metrics import METRICS, PERCENT, aggregate, over_seeds, per_scene
from nolo.fileio import write_json

HEADERS = {"sr": "SR(%)", "spl": "SPL(%)", "tl": "TL", "ne": "NE"}

VIDEO_FPS = 10
VIDEO_CRF, VIDEO_PRESET = 33, "ultrafast"
"""x264 settings of a preview: about 0.9 MB for 300 steps, encoded in a third of the time that
"veryfast" (crf 28: 0.6 MB) takes, which is about as long as rendering the views again."""
VIDEO_MAX_FRAMES = MAX_STEPS + 1
"""Every pose of an episode of the paper's budget; a longer one is shown at evenly spaced poses."""
VIDEO_HEIGHT = 360
"""Pixels of the view and of the map beside it."""
CAPTION_HEIGHT = 24
"""Pixels of the caption strip below them."""
OUTCOME_RGB = {True: (44, 160, 44), False: (214, 39, 40)}  # matplotlib's tab:green and tab:red, as on the maps


def setting_of(rec: dict) -> str:
    return f"{rec['protocol']}-{rec['success_mode']}-{int(rec['max_steps'])}"


def _scale(metric: str, value: float) -> float:
    return 100.0 * value if metric in PERCENT else value


def _fmt(metric: str, value: float, std: float | None = None) -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    s = f"{_scale(metric, value):.2f}"
    return s if std is None else f"{s} ± {_scale(metric, std):.2f}"


def _column_label(group: tuple[str, str]) -> str:
    family, split = group
    return f"{family}/{split}"


def summarise(records: list[dict]) -> dict:
    """Every aggregate of one setting's records, JSON-ready."""
    methods = list(dict.fromkeys(r["method"] for r in records))
    splits = sorted({(r["family"], r["split"]) for r in records})
    families = sorted({r["family"] for r in records})
    recs = [{**r, "family_split": _column_label((r["family"], r["split"]))} for r in records]
    split_seed = aggregate(recs, by=("method", "seed", "family_split"))
    split_mean = over_seeds(split_seed)
    family_seed = aggregate(recs, by=("method", "seed", "family"))
    family_mean = over_seeds(family_seed)
    scenes = per_scene(recs, by=("method", "seed"))
    return {
        "methods": methods,
        "splits": [_column_label(s) for s in splits],
        "families": families,
        "per_split_seed": [{"method": k[0], "seed": k[1], "split": k[2], **v} for k, v in split_seed.items()],
        "per_split": [{"method": k[0], "split": k[1], **v} for k, v in split_mean.items()],
        "per_family_seed": [{"method": k[0], "seed": k[1], "family": k[2], **v} for k, v in family_seed.items()],
        "per_family": [{"method": k[0], "family": k[1], **v} for k, v in family_mean.items()],
        "per_scene": [{"method": k[0], "seed": k[1], "scene_id": k[2], **v} for k, v in scenes.items()],
    }


def comparison_rows(summary: dict) -> tuple[list[str], list[list[str]]]:
    """The performance-comparison table: one row per method, SR/SPL/TL/NE per split."""
    cell = {(r["method"], r["split"]): r for r in summary["per_split"]}
    header = ["Method"] + [f"{s} {HEADERS[m]}" for s in summary["splits"] for m in METRICS]
    rows = []
    for method in summary["methods"]:
        row = [method]
        for s in summary["splits"]:
            r = cell.get((method, s))
            row += [_fmt(m, r[m]) if r else "-" for m in METRICS]
        rows.append(row)
    return header, rows


def ablation_rows(summary: dict) -> tuple[list[str], list[list[str]]]:
    """The ablation table: one row per method, mean ± std over seeds per family."""
    cell = {(r["method"], r["family"]): r for r in summary["per_family"]}
    header = ["Method", "seeds"] + [f"{f} {HEADERS[m]}" for f in summary["families"] for m in METRICS]
    rows = []
    for method in summary["methods"]:
        seeds = max((cell[(method, f)]["seeds"] for f in summary["families"] if (method, f) in cell), default=0)
        row = [method, str(seeds)]
        for f in summary["families"]:
            r = cell.get((method, f))
            row += [_fmt(m, r[m], r[m + "_std"]) if r else "-" for m in METRICS]
        rows.append(row)
    return header, rows


def markdown_table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines) + "\n"


def _write_csv(path: Path, header: list[str], rows: list[list[str]]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(header)
    w.writerows(rows)
    _write_text(path, buf.getvalue())


def _write_text(path: Path, text: str) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)


def bar_chart(summary: dict, metric: str, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cell = {(r["method"], r["split"]): r for r in summary["per_split"]}
    methods, splits = summary["methods"], summary["splits"]
    width = 0.8 / max(len(splits), 1)
    fig, ax = plt.subplots(figsize=(max(4.0, 1.2 * len(methods) + 2), 3.6), dpi=110)
    x = np.arange(len(methods))
    for j, s in enumerate(splits):
        vals = [_scale(metric, cell[(m, s)][metric]) if (m, s) in cell else 0.0 for m in methods]
        errs = [_scale(metric, cell[(m, s)][metric + "_std"]) if (m, s) in cell else 0.0 for m in methods]
        ax.bar(x + (j - (len(splits) - 1) / 2) * width, vals, width, yerr=errs, capsize=3, label=s)
    ax.set_xticks(x, methods, rotation=20, ha="right")
    ax.set_ylabel(HEADERS[metric])
    ax.set_ylim(0, 100)
    ax.set_title(title)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def sample_episodes(records: list[dict], count: int) -> list[dict]:
    """Up to `count` records with paths: a success and a failure of each method first, then more."""
    with_path = [r for r in records if r.get("path")]
    picked, seen = [], set()
    for want in (True, False):
        for method in dict.fromkeys(r["method"] for r in with_path):
            for r in with_path:
                if r["method"] == method and r["success"] == want and id(r) not in seen:
                    picked.append(r)
                    seen.add(id(r))
                    break
    picked += [r for r in with_path if id(r) not in seen]
    return picked[:count]


def _floor_plan(rec: dict, dataset_root):
    """The episode's scene record (None without a dataset) and its floor plan (None for a scene
    whose backend has none to draw: only the embedded MiniWorld scenes have one)."""
    from nolo.data.dataset import Dataset
    from nolo.simulator.backends import DEFAULT_BACKEND, get_backend
    from nolo.simulator.scenes import SceneSpec

    scene = Dataset(dataset_root).scene(rec["scene_id"]) if dataset_root is not None else None
    spec = get_backend(scene.backend if scene is not None else DEFAULT_BACKEND).scene(rec["scene_id"])
    return scene, spec if isinstance(spec, SceneSpec) else None


def _context_path(scene):
    from nolo.simulator.topdown import MapPath

    return MapPath(scene.poses, "context video", "#9a9a9a", 1.0, mark_start=False, mark_end=False)


def episode_map(rec: dict, dataset_root, path: Path) -> bool:
    """Draw an episode's path on its scene's floor plan; False (nothing drawn) for a scene whose
    backend has no floor plan to draw."""
    from nolo.simulator.topdown import MapPath, save_map

    scene, spec = _floor_plan(rec, dataset_root)
    if spec is None:
        return False
    paths = [_context_path(scene)] if scene is not None else []
    outcome = "success" if rec["success"] else "failure"
    paths.append(MapPath(np.asarray(rec["path"]), f"{rec['method']} ({outcome}, {int(rec['tl'])} steps)",
                         "tab:green" if rec["success"] else "tab:red", 1.8))
    category = spec.objects[rec["object_id"]].category
    save_map(spec, path, paths, highlight=rec["object_id"],
             title=f"{rec['episode_id']}: {rec['method']}, goal {category} (dashed ring: 1 m)")
    return True


def episode_video(rec: dict, dataset_root, path: Path) -> bool:
    """Write an MP4 of the episode: at each recorded pose the agent's view beside the floor plan
    with the path so far, and a caption. The views are rendered again from the poses by a
    simulator with the dataset's settings, so they are what the policy saw, without running it.

    False (nothing written) without a dataset (its settings are needed), for a scene whose backend
    has no floor plan, and, with a warning, when the video cannot be encoded (no H.264 encoder).
    """
    import av

    from nolo.data.video import write_video
    from nolo.simulator.backends import make_simulator
    from nolo.simulator.topdown import map_image

    if dataset_root is None:
        return False
    scene, spec = _floor_plan(rec, dataset_root)
    if spec is None:
        return False
    poses = np.asarray(rec["path"], dtype=float)
    board = map_image(spec, [_context_path(scene)], height=VIDEO_HEIGHT, highlight=rec["object_id"],
                      title=f"goal: {spec.objects[rec['object_id']].category}")
    path.parent.mkdir(parents=True, exist_ok=True)
    sim = make_simulator(scene.backend, scene.simulator_config)
    try:
        sim.load_scene(spec)
        write_video(path, _video_frames(rec, poses, sim, board), fps=VIDEO_FPS, crf=VIDEO_CRF,
                    preset=VIDEO_PRESET)
    except (av.error.FFmpegError, av.codec.codec.UnknownCodecError) as exc:
        warnings.warn(f"no video of episode {rec['episode_id']} ({rec['method']}): cannot encode H.264: {exc}",
                      stacklevel=2)
        return False
    finally:
        sim.close()
    return True


def _video_frames(rec: dict, poses: np.ndarray, sim, board):
    """The frames, one at a time (a 500-step episode's would take 400 MB): the path is drawn
    segment by segment onto one copy of the map, and the agent onto a copy of that per frame."""
    import cv2

    from nolo.simulator.protocol import Pose

    colour = OUTCOME_RGB[bool(rec["success"])]
    pixels = board.to_pixels(poses)
    trail = board.rgb.copy()
    _draw_start(trail, pixels[0], colour)
    shown = _frame_indices(len(poses))
    drawn = 0
    for k in shown:
        for i in range(drawn, k):
            cv2.line(trail, *(_fixed(p) for p in pixels[i : i + 2]), colour, 2, cv2.LINE_AA, _SHIFT)
        drawn = k
        here = trail.copy()
        _draw_agent(here, board, poses[k], colour)
        view = cv2.resize(sim.reset(Pose(*poses[k])).frame, (board.rgb.shape[0],) * 2, interpolation=cv2.INTER_LINEAR)
        yield np.vstack([np.hstack([view, here]), _caption(_step_caption(rec, poses, k), view.shape[1] + here.shape[1])])


_SHIFT = 4  # OpenCV draws at 1/16-pixel precision with points given in fixed point


def _fixed(point: np.ndarray) -> tuple[int, int]:
    return tuple(int(v) for v in np.round(point * (1 << _SHIFT)))


def _frame_indices(n: int) -> np.ndarray:
    """The poses shown: every one, or VIDEO_MAX_FRAMES evenly spaced ones from the first to the last."""
    if n <= VIDEO_MAX_FRAMES:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, VIDEO_MAX_FRAMES).round().astype(int))


def _draw_start(img: np.ndarray, pixel: np.ndarray, colour) -> None:
    import cv2

    cv2.circle(img, _fixed(pixel), 6 << _SHIFT, colour, -1, cv2.LINE_AA, _SHIFT)
    cv2.circle(img, _fixed(pixel), 6 << _SHIFT, (0, 0, 0), 1, cv2.LINE_AA, _SHIFT)


def _draw_agent(img: np.ndarray, board, pose: np.ndarray, colour) -> None:
    """A ringed dot at the agent's position and an arrow 0.5 m along its heading (which grows with
    left turns: 0 looks along +x, 90 degrees along -z, as draw_map's start arrow)."""
    import cv2

    x, z, heading = pose
    centre, tip = board.to_pixels(np.array([(x, z), (x + 0.5 * math.cos(heading), z - 0.5 * math.sin(heading))]))
    cv2.arrowedLine(img, _fixed(centre), _fixed(tip), (0, 0, 0), 2, cv2.LINE_AA, _SHIFT, 0.35)
    cv2.circle(img, _fixed(centre), 5 << _SHIFT, colour, -1, cv2.LINE_AA, _SHIFT)
    cv2.circle(img, _fixed(centre), 5 << _SHIFT, (0, 0, 0), 1, cv2.LINE_AA, _SHIFT)


def _step_caption(rec: dict, poses: np.ndarray, k: int) -> str:
    n = len(poses) - 1
    text = f"{rec['episode_id']}  {rec['method']} s{rec['seed']}  step {k}/{n}: {_move(poses, k)}"
    return f"{text}  -> {_outcome(rec)}" if k == n else text


def _move(poses: np.ndarray, k: int) -> str:
    """The action that led to pose k, read from the poses (the records keep no actions)."""
    if k == 0:
        return "start"
    (x0, z0, h0), (x1, z1, h1) = poses[k - 1], poses[k]
    if math.hypot(x1 - x0, z1 - z0) > 1e-3:
        return "forward"
    turn = math.atan2(math.sin(h1 - h0), math.cos(h1 - h0))
    return "turn left" if turn > 1e-3 else "turn right" if turn < -1e-3 else "blocked"


def _outcome(rec: dict) -> str:
    if rec["success"]:
        return "success (STOP)" if rec.get("stopped") else "success"
    return "failure (STOP away from the goal)" if rec.get("stopped") else "failure (step budget spent)"


def _caption(text: str, width: int) -> np.ndarray:
    import cv2

    strip = np.full((CAPTION_HEIGHT, width, 3), 255, dtype=np.uint8)
    cv2.putText(strip, text, (6, CAPTION_HEIGHT - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return strip


def _episode_caption(rec: dict) -> str:
    return (f"{rec['episode_id']} — {rec['method']} (seed {rec['seed']}): {'success' if rec['success'] else 'failure'}, "
            f"SPL {100 * rec['spl']:.1f} %, {int(rec['tl'])} steps, NE {rec['ne']:.2f} m")


def _html_table(header: list[str], rows: list[list[str]]) -> str:
    head = "".join(f"<th>{html.escape(h)}</th>" for h in header)
    body = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in rows)
    # the comparison table gets 4 columns per split: wide ones scroll inside their box, not the page
    return f"<div class='table-wrap'><table><thead><tr>{head}</tr></thead><tbody>{body}</tbody></table></div>"


def write_report(records: list[dict], out_dir, dataset_root=None, maps: int = 6, videos: int = 1,
                 title: str = "nolo evaluation") -> Path:
    """Write the results folder (see the module docstring); returns the index.html path.

    Per setting, `maps` sample episodes get a map and the first `videos` of them a video (a
    few seconds each to make: the first is a success where there is one)."""
    out_dir = Path(out_dir)
    if not records:
        raise ValueError("no episode results to report")
    missing = [k for k in ("method", "seed", "protocol", "success_mode", "max_steps", "family", "split", "scene_id", *METRICS)
               if k not in records[0]]
    if missing:
        raise ValueError(f"episode records lack {', '.join(missing)}")
    out_dir.mkdir(parents=True, exist_ok=True)
    by_setting: dict[str, list[dict]] = defaultdict(list)
    for r in records:
        by_setting[setting_of(r)].append(r)
    everything = {"settings": {}, "episodes": [{k: v for k, v in r.items() if k != "path"} for r in records]}
    sections = []
    for setting, recs in sorted(by_setting.items()):
        d = out_dir / setting
        (d / "maps").mkdir(parents=True, exist_ok=True)
        summary = summarise(recs)
        everything["settings"][setting] = summary
        ch, crows = comparison_rows(summary)
        ah, arows = ablation_rows(summary)
        _write_text(d / "comparison.md", markdown_table(ch, crows))
        _write_csv(d / "comparison.csv", ch, crows)
        _write_text(d / "ablation.md", markdown_table(ah, arows))
        _write_csv(d / "ablation.csv", ah, arows)
        for metric in ("sr", "spl"):
            bar_chart(summary, metric, d / f"{metric}.png", f"{HEADERS[metric]} ({setting})")
        samples = sample_episodes(recs, max(maps, videos))
        clips = []
        for rec in samples[:videos]:
            name = f"{rec['episode_id']}__{rec['method']}-s{rec['seed']}.mp4"
            if episode_video(rec, dataset_root, d / "videos" / name):
                clips.append((f"{setting}/videos/{name}", _episode_caption(rec)))
        figures = []
        for rec in samples[:maps]:
            name = f"{rec['episode_id']}__{rec['method']}-s{rec['seed']}.png"
            if episode_map(rec, dataset_root, d / "maps" / name):
                figures.append((f"{setting}/maps/{name}", _episode_caption(rec)))
        protocol, mode, steps = setting.split("-")
        sections.append(
            f"<section><h2>Start protocol <code>{html.escape(protocol)}</code>, success <code>{html.escape(mode)}</code>, "
            f"budget {html.escape(steps)} steps — {len(recs)} episodes</h2>"
            f"<h3>Performance comparison (mean over seeds)</h3>{_html_table(ch, crows)}"
            f"<h3>Per family, mean ± std over training seeds</h3>{_html_table(ah, arows)}"
            f"<div class='charts'><img src='{setting}/sr.png' alt='SR per method and split'>"
            f"<img src='{setting}/spl.png' alt='SPL per method and split'></div>"
            "<h3>Sample episodes</h3><div class='maps'>"
            + "".join(f"<figure class='video'><video src='{html.escape(src)}' controls muted loop preload='metadata'>"
                      f"</video><figcaption>{html.escape(cap)} (video: view and map, step by step)</figcaption></figure>"
                      for src, cap in clips)
            + "".join(f"<figure><img src='{html.escape(src)}' alt='map'><figcaption>{html.escape(cap)}</figcaption></figure>"
                      for src, cap in figures)
            + "</div></section>"
        )
    write_json(out_dir / "results.json", everything)
    page = (
        "<!DOCTYPE html><html lang='en'><head><meta charset='utf-8'>"
        f"<title>{html.escape(title)}</title><style>"
        "body{font-family:sans-serif;margin:2em;max-width:1400px}"
        ".table-wrap{max-width:100%;overflow-x:auto;margin:1em 0}table{border-collapse:collapse;font-size:13px}"
        "td,th{border:1px solid #bbb;padding:3px 7px;text-align:right;white-space:nowrap}"
        "th{white-space:normal;min-width:4em}td:first-child,th:first-child{text-align:left}"
        "th{background:#eef}.charts img{max-width:48%;margin-right:1%}.maps{display:flex;flex-wrap:wrap;gap:12px}"
        "figure{width:420px;margin:0}figure img,figure video{width:100%}figure.video{width:640px}"
        "figcaption{font-size:12px}"
        "</style></head><body>"
        f"<h1>{html.escape(title)}</h1><p>SR and SPL in %, TL in steps, NE in metres (geodesic). "
        "Split values are means over scenes of per-scene means. Files: <a href='results.json'>results.json</a>.</p>"
        + "".join(sections) + "</body></html>\n"
    )
    index = out_dir / "index.html"
    _write_text(index, page)
    return index
