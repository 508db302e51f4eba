"""From frame pairs to actions: motion hypotheses, per-video self-calibration, decision, confidence.

Why hypotheses and not a threshold on raw flow: a 30 degree turn shifts the image by about a
third of its width (more with a narrower lens). Classic flow (DIS, Farneback) cannot follow
such a jump from a zero start and reports near-zero flow for most turns. So every pair is
scored under a few explicit camera motions; each motion pre-warps the second frame, the
flow backend measures what is left, and the photometric residual after that flow says how
well the motion explains the pair:

* forward: a zoom about the image centre by z in FORWARD_ZOOMS (1.0 = no or far motion;
  larger for a 0.25 m step towards a near wall; zoom does not depend on the field of view);
* turn left: the image content shifts right by +c (flow x > 0);
* turn right: shift by -c.

c (the turn's image shift as a fraction of the width) is not known: it depends on the turn
angle and the field of view. It is calibrated per video without labels: the pairs worst
explained by forward motion are searched over a grid of shifts of both signs, each pair that
a shift explains clearly better than forward motion votes for |shift| (weighted by how much
better), and c is the weighted mode. Left and right turns have the same magnitude, so they
pool into one estimate. Momentum leaves part of each turn in the next pair, so the votes can
show several modes (fractions of the turn): each voter's whole image motion (its shift plus the
flow left after it) is fitted with a pure rotation (`parallax_fit`), and the largest mode of the
rotation-dominated voters is the turn when it holds a fair share of them and the top mode's shift
explains its voters clearly worse (else it is a texture alias). Pairs whose frames are (almost) identical are blocked forward moves
and are labelled MOVE_FORWARD with confidence 1.

After the decision, per-video patterns correct what single pairs cannot show: turns that carry
momentum (each pair then gets its own turn size, and the rotation a turn leaves in the next pair
goes to that pair's forward move), slides along walls (turns that moved with parallax), unsure
forward moves right after a block in a video that turns after blocks, and turns a codec froze.
"""

from __future__ import annotations

import functools
import math
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from nolo.actions import Action

FORWARD_ZOOMS = (1.0, 1.3, 1.7)
# Mean absolute grey-level difference (0-255 scale, 48 px) below which a pair counts as "no
# motion". Repeated frames through H.264 (crf 20) measured <= 0.19 at the 99th percentile;
# a turn in front of a nearly blank wall can change the frame by as little as 0.2-1 grey
# levels, and those pairs are better left to the hypotheses than called blocked.
STATIC_MAD = 0.25
# Mean grey-level change between two frames below which no exposure correction is made.
EXPOSURE_TOLERANCE = 1.0
# A hypothesis's brightness gain stays within this fraction of the whole pair's (below): under a
# free gain, a turn in front of plain walls lines up a wall of one grey with a wall of another
# at a large, wrong shift (measured: 34 of 56 calibration votes of a flickering house video).
GAIN_BAND = 0.25
# A video whose median relative change of mean brightness between moving frames exceeds this
# has a varying exposure (auto exposure, flicker): its pairs are compared exposure-matched. In a
# steady video brightness changes mostly with the view (a turn to a darker wall), which is
# evidence of the motion and is kept.
EXPOSURE_JITTER = 0.03
CALIB_SHIFTS = (0.08, 0.8)  # turn shifts searched, fraction of width (30 deg: ~0.2 at 110 deg FOV, ~0.8 at 40)
CALIB_PAIRS = 60
# Calibration on the rotation modes (see calibrate_turn_shift): a voter counts when the pure
# rotation model leaves under ROT_RESIDUAL_MAX px (at 48 px) of its whole image motion unexplained
# and its turn beats forward by ROT_GAIN_MIN; a mode larger than the top one is the turn when it
# holds MODE_SHARE of the top mode's weight and the top mode's shift explains its voters at least
# 1/ALIAS_RATIO times worse (not a repeating texture lining a turn up at a second shift).
ROT_RESIDUAL_MAX = 0.6
ROT_GAIN_MIN = 0.6
ALIAS_RATIO = 0.5
MODE_SHARE = 0.3
RESIDUE_SHARE = 0.6  # share of the top mode's voters that follow a larger turn for the top mode to count as momentum's residue
MODE_BELOW = 0.75  # a rotation mode below this share of the top mode is a momentum residue, never the turn
# Horizontal fields of view tried for the exact turn model (degrees); a phone's main camera is ~65-75.
YAW_FOVS = (35.0, 50.0, 65.0, 80.0, 95.0, 110.0)
YAW_PITCHES = (0.0, -10.0, -20.0, -30.0)  # camera pitch (degrees, negative = looking down) tried with them
YAW_VOTERS = 16  # voters used to pick the turn model (candidates are compared on the warp alone: no flow)
# Centre shifts tried for each yaw model, relative to the pure-shift estimate (which overestimates it).
YAW_SHIFT_SCALES = np.arange(0.70, 1.051, 0.05)
# A pair labelled a turn whose whole image motion a pure rotation explains SLIDE_ROTATION times
# worse than the video's median turn does, and that forward motion explains nearly as well (its
# residual within SLIDE_FORWARD times the turn's), moved with parallax: a forward step sliding
# along a wall (a game engine's collision response), not a turn. Relabelled MoveForward.
SLIDE_ROTATION = 2.0
SLIDE_FORWARD = 1.5
# ... or where the forward move explains more than SLIDE_SHARE of the pair's textured pixels better
# than the turn does (a slide leaves the far end of the view where it was; a turn moves all of it)
# and a pure rotation explains the whole motion SLIDE_SHARE_ROTATION times worse than the median turn.
SLIDE_SHARE = 0.35
SLIDE_SHARE_ROTATION = 1.2
# With the lens calibrated, also a slide: the video's lens rotated by the best angle explains the
# motion SLIDE_LENS_RATIO times worse than a free rotation polynomial does (Doom's slides: median
# 2x; turns of the houses and of MuJoCo, whose camera sits off the turning axis: mostly under
# 1.7x), and SLIDE_LENS_ROTATION times worse than the video's median turn (or
# SLIDE_SHARE_ROTATION times with the forward share above).
SLIDE_LENS_RATIO = 1.7
SLIDE_LENS_ROTATION = 2.5
# Where the lens misfit is also SLIDE_LENS_STRONG times the median turn's, forward need only be
# within SLIDE_FORWARD_STRONG times the turn's residual (Doom's glides: the slide carries on
# into the next pair, and forward explains it less well).
SLIDE_LENS_STRONG = 3.5
SLIDE_FORWARD_STRONG = 2.5
# Only the first test (SLIDE_ROTATION, forward within SLIDE_FORWARD) holds in every video; the
# milder ones (forward share, lens misfit, forward a more distant second) only in a video that
# slides: where at least SLIDE_VIDEO_SHARE of its turn-labelled pairs pass one of the tests
# (Doom: 0.17-0.34). In a video that does not slide, what passes them is mostly true turns (a
# camera off the turning axis, a codec's blocks, blur, noise; MuJoCo 0.05-0.16, H.264 crf 42
# 0.02-0.13, the houses at most 0.02).
SLIDE_VIDEO_SHARE = 0.15
# In a video that slides, a turn label under SLIDE_SIZE_SURE whose best turn of its sign on the warp
# alone is outside SLIDE_SIZE_BAND times the calibrated turn is a slide (a turn of the video's size
# lines its frames up; a slide along a wall moves the view by what its distance to the wall says).
SLIDE_SIZE_SURE = 0.8
SLIDE_SIZE_BAND = (0.8, 1.25)
# ... and where forward (its best zoom), on the warp alone too, is within SLIDE_SIZE_FORWARD times
# that best turn: a turn taken while gliding is still a clear rotation, of a shifted size.
SLIDE_SIZE_FORWARD = 2.0
# The other way round: an unsure forward label (under TURN_SHARE_SURE) whose changed, textured
# pixels the better turn explains for all but FORWARD_SHARE_MAX of them is that turn (a turn in front of a
# plain wall, where the pixels that did not change, or changed little, favour forward), in a video
# that does not slide.
TURN_SHARE_SURE = 0.5
FORWARD_SHARE_MAX = 0.3
# The second stage, learned per video from its own labels (self-training, `self_train`): a logistic
# regression fitted on the video's confident moving pairs (confidence >= SELF_SURE, their labels as
# the targets) relabels the close calls of the decision (confidence < SELF_UNSURE, labelled by the
# smallest residual: labels the patterns set keep their own evidence) where it gives another action
# a probability of at least SELF_PROB. Its features are the pair's residuals over the best one in
# units of the temperature, clipped at SELF_MARGIN_CLIP (a confident pair's margins are 14-23x an
# unsure one's: unclipped, the model extrapolates a small forward margin to "forward"), how well
# the best hypothesis explains the pair against the video's median, the repeated-pixel share, the
# best zoom, the labels and confidences of the SELF_CONTEXT pairs on either side, and the distance
# to the no-motion pairs before and after. Only in a video that does not slide and whose turns do
# not carry momentum (calib["momentum_residue"]): there the close calls are mostly slides, turns
# taken while gliding and the residues after turn runs, which the confident pairs do not show.
SELF_SURE = 0.8
SELF_UNSURE = 0.6
SELF_PROB = 0.8
SELF_MARGIN_CLIP = 2.0
SELF_CONTEXT = 2
SELF_MIN_CLASS = 5  # confident pairs of every action needed to fit it
# The decision's evidence per hypothesis (`with_warp_alone`): the residual after the flow plus
# FLOW_FREE_WEIGHT times the residual of the warp alone (no flow), in the flow residual's units
# (scaled by the ratio of the two's medians over the video's moving pairs). The flow can patch up
# a wrong hypothesis, or spoil the right one (a codec's blocks, a plain wall: DIS finds a
# sideways shift at the centre, which the centre term then penalises), and the warp alone cannot
# follow a small extra motion (drift, bob, half steps): each checks the other. 0 switches it off.
FLOW_FREE_WEIGHT = 1.0
# A blocked forward move leaves the frame unchanged; trying forward again stays blocked, so the
# moving pair after it is a turn. A video follows that pattern (a collector's walk, a robot that
# turns when it bumps) when at least BLOCK_TURN_SHARE of the confident moving pairs right after
# its no-motion pairs are turns (at least BLOCK_MIN of them; a video of a walker who pauses
# does not); then the unsure forward labels right after its no-motion pairs become the better turn.
BLOCK_MIN = 5
BLOCK_TURN_SHARE = 0.8
BLOCK_SURE = 0.8
# A moving pair whose second frame repeats at least this share of the first frame's pixels exactly
# (48 px) shows little of its motion: a codec's skipped blocks (H.264 crf 42: a turn in front of a
# plain wall, its motion delivered pairs later). Right after a block such a pair is no confident
# evidence either way: it is left out of the share above, and a forward label there is unsure.
# Rendered and lightly compressed videos: the houses' moving pairs 0.06 (median), 0.55 at the 99th
# percentile, none right after a block labelled forward.
REPEATED_SHARE = 0.5
# A video's turns carry momentum when its top rotation mode is their residue (see RESIDUE_SHARE)
# or when at least RESIDUE_RUN_SHARE of its runs of turns (at least RESIDUE_RUNS runs) end in a
# rotation of the same sign under RESIDUE_RATIO of the run's turns (see momentum_from_runs; turn
# sizes measured from TURN_RANGE_FROM x the calibrated turn). Its turns then get a size per pair,
# and the residues right after a turn are relabelled MoveForward.
TURN_RANGE_FROM = 0.5
RESIDUE_RATIO = 0.5
RESIDUE_GAIN = 0.7
RESIDUE_RUNS = 5
RESIDUE_RUN_SHARE = 0.5
MIN_VOTES = 2.0  # below this total vote weight the video is taken to contain no turns
MIN_OVERLAP = 0.15
COARSE_CHUNK = 1 << 17  # valid pixels of hypotheses the flow-free search warps in one remap
COARSE_ROW = 256  # their maps are packed into rows this long
COARSE_CACHE_BYTES = 32 << 20  # packed maps kept per scorer
CENTRE_TOLERANCE = 0.05  # fraction of width: residual sideways flow at the centre a right hypothesis may leave
TEXTURE_FLOOR = 1.0
TEXTURE_WEIGHT = 2.0  # weight of the texture-conservation term against the normalised residual  # grey levels per pixel: keeps a blank frame's ratio finite  # a hypothesis leaving less of the frame comparable than this is not scored


@dataclass
class PairDetails:
    """Per-pair quantities behind the labels (for diagnosis and the benchmark)."""

    errors: np.ndarray  # (N-1, 3) residual of forward / left / right; nan where not scored
    static: np.ndarray  # (N-1,) bool
    calibration: dict[str, Any] = field(default_factory=dict)
    features: dict[str, np.ndarray] = field(default_factory=dict)  # more per-pair quantities (repeated share, best zoom)


class DenseScorer:
    """Scores hypotheses with a dense flow backend: residual after hypothesis warp + flow."""

    def __init__(self, backend):
        self.backend = backend
        self._grid: dict[tuple, Any] = {}
        self._map_cache: OrderedDict[tuple, tuple] = OrderedDict()
        self.exposure = False  # match the brightness per hypothesis (set per video by label_pairs)
        self.last_flows: list = []  # (flow, valid, residual) after each hypothesis of the last errors() call (None: not scored)
        # refine=False scores a list of hypotheses with one remap of their stacked maps and
        # vectorised masked sums (`_coarse_errors`): the same numbers as one at a time (False)
        self.batch_coarse = True
        self._stack_cache: dict[tuple, list] = {}
        self._stack_bytes = 0

    def grid(self, h: int, w: int):
        if (h, w) not in self._grid:
            gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
            self._grid[(h, w)] = (gx, gy)
        return self._grid[(h, w)]

    def grid2(self, h: int, w: int) -> np.ndarray:
        """The pixel grid as one (h, w, 2) float32 array of (x, y)."""
        key = (h, w, 2)
        if key not in self._grid:
            self._grid[key] = np.dstack(self.grid(h, w))
        return self._grid[key]

    def _maps(self, kind: str, p, h: int, w: int):
        # The same few hypotheses are applied to every pair of a video: build their maps once.
        key = (kind, p, h, w)
        hit = self._map_cache.get(key)
        if hit is not None:
            self._map_cache.move_to_end(key)
            return hit
        gx, gy = self.grid(h, w)
        return self._store_maps(key, *hypothesis_map(kind, p, gx, gy, w, h))

    def _store_maps(self, key: tuple, mx: np.ndarray, my: np.ndarray):
        h, w = key[2], key[3]
        valid = (mx >= 0) & (mx <= w - 1) & (my >= 0) & (my <= h - 1)  # nan compares False
        mx, my = _nan_to(mx, -1.0), _nan_to(my, -1.0)
        if len(self._map_cache) > 512:  # calibration grids come and go: drop the least recently used
            self._map_cache.popitem(last=False)
        hit = self._map_cache[key] = (mx, my, valid, float(valid.mean()), valid.astype(np.uint8))
        return hit

    def _build_yaw_maps(self, hyps: list, h: int, w: int) -> None:
        """Build the maps of a list's yaw hypotheses not built yet, several at once (`yaw_maps`)."""
        todo = list(dict.fromkeys(p for kind, p in hyps if kind == "yaw" and ("yaw", p, h, w) not in self._map_cache))
        if len(todo) < 2:
            return
        gx, gy = self.grid(h, w)
        for j in range(0, len(todo), 64):
            part = todo[j:j + 64]
            for p, mx, my in zip(part, *yaw_maps(part, gx, gy, w, h), strict=True):
                self._store_maps(("yaw", p, h, w), mx, my)

    def prepare(self, a: np.ndarray, b: np.ndarray):
        af = a.astype(np.float32)
        # Texture of the first frame: residuals are divided by it over the same pixels, so a
        # hypothesis gains nothing from keeping only a blank stretch of wall in view.
        # The brightness ratio of the whole frames: an exposure change belongs to the pair.
        mb = float(cv2.mean(b)[0])
        gain = float(cv2.mean(a)[0]) / mb if mb >= 1.0 else 1.0
        return a, b, af, _texture(a if a.dtype == np.uint8 else af), gain

    def errors(self, state, hyps: list[tuple[str, float]], refine: bool = True) -> np.ndarray:
        """Residual of each hypothesis; `refine=False` skips the flow (a cheap coarse search)."""
        if not refine and self.batch_coarse:
            return self._coarse_errors(state, hyps)
        a, b, af, tex, gain = state
        h, w = a.shape
        gxy = self.grid2(h, w)
        lo, hi = (0.0, 0.0), (float(w - 1), float(h - 1))
        c0, c1 = int(round(w * 0.375)), int(round(w * 0.625))
        out = np.full(len(hyps), np.nan, dtype=np.float64)
        self.last_flows = [None] * len(hyps)
        for i, (kind, p) in enumerate(hyps):
            mx, my, valid, overlap, valid8 = self._maps(kind, p, h, w)
            if overlap < MIN_OVERLAP:
                continue
            # Replicated borders keep the flow from locking onto an artificial black edge.
            bw = cv2.remap(b, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            if self.exposure:
                bw = match_exposure(a, bw, valid8, around=gain)
            if not refine:  # the same quantities as below without the flow (masked means: fast)
                res = cv2.mean(cv2.absdiff(bw, a), mask=valid8)[0]
                out[i] = float(res / (cv2.mean(tex, mask=valid8)[0] + TEXTURE_FLOOR))
                continue
            f = self.backend.flow(a, bw)
            fxy = f + gxy  # where each pixel's flow lands: (x + u, y + v), one two-channel map
            back = cv2.remap(bw, fxy, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
            # Valid under the hypothesis, landing inside the frame, and (where the pre-warp reached
            # outside the frame, the pixel has no partner in b) on a pixel the pre-warp had: 0/1.
            ok8 = cv2.bitwise_and(cv2.inRange(fxy, lo, hi), valid8)
            ok8 = cv2.bitwise_and(ok8, cv2.remap(valid8, fxy, None, cv2.INTER_NEAREST))
            ok = ok8.view(np.bool_)
            if cv2.countNonZero(ok8) < MIN_OVERLAP * ok.size:
                continue
            full = cv2.absdiff(back, a).astype(np.float32)
            self.last_flows[i] = (f, ok, full)  # the flow, where it is valid, the per-pixel residual
            ta = _mean32(tex[ok])
            e = _mean32(full[ok]) / (ta + TEXTURE_FLOOR)
            # The residual is measured in the first frame only, so content that appears in the
            # second frame (where the hypothesis says it should already have been visible) would
            # go unpunished: compare how much texture each frame has over the shared view.
            tb = _mean32(_texture(bw)[ok])
            e += TEXTURE_WEIGHT * abs(tb - ta) / (ta + tb + 2 * TEXTURE_FLOOR)
            # Under the right hypothesis the flow left over at the image centre is ~0 (a turn is
            # a shift there, a forward step's focus of expansion is there). A wrong hypothesis
            # that the flow patched up photometrically leaves a sideways shift: penalise it.
            m = _median(f[:, c0:c1, 0]) / w
            out[i] = float(e * (1.0 + (m / CENTRE_TOLERANCE) ** 2))
        return out


    def _stacked(self, hyps: list, h: int, w: int) -> list:
        """The valid pixels of a list of hypotheses (those over MIN_OVERLAP), in chunks of at most
        COARSE_CHUNK pixels: per chunk (the hypotheses' indices, the map x and map y of their
        valid pixels packed into rows of COARSE_ROW, the pixels' flat indices in the frame, where
        each hypothesis's pixels start and how many they are, the valid masks as 0/1 floats
        (K, h*w), the pixel counts' reciprocals). Kept per hypothesis list (callers repeat their grids)."""
        key = (tuple(hyps), h, w)
        hit = self._stack_cache.get(key)
        if hit is not None:
            return hit
        self._build_yaw_maps(hyps, h, w)
        maps = [self._maps(kind, p, h, w) for kind, p in hyps]
        keep = [i for i, m in enumerate(maps) if m[3] >= MIN_OVERLAP]
        counts = {i: int(np.count_nonzero(maps[i][2])) for i in keep}
        # Sums of up to h*w grey levels or textures (multiples of 1/8 up to 255) are exact in
        # float32 while they stay under 2**24 eighths; beyond that, float64.
        dtype = np.float32 if 255 * 8 * h * w < 2 ** 24 else np.float64
        chunks, j, size = [], 0, 0
        while j < len(keep):
            idx, n = [], 0
            while j < len(keep) and (not idx or n + counts[keep[j]] <= COARSE_CHUNK):
                idx.append(keep[j])
                n += counts[keep[j]]
                j += 1
            pad = -n % COARSE_ROW
            packed = [np.concatenate([maps[i][c][maps[i][2]] for i in idx] + [np.zeros(pad, np.float32)]).reshape(-1, COARSE_ROW)
                      for c in (0, 1)]
            flat = np.concatenate([np.flatnonzero(maps[i][2]) for i in idx])
            sizes = np.array([counts[i] for i in idx])
            starts = np.r_[0, np.cumsum(sizes)[:-1]]
            vf = np.stack([maps[i][2].reshape(-1) for i in idx]).astype(dtype)
            chunks.append((np.array(idx), packed[0], packed[1], flat, starts, sizes, vf, 1.0 / sizes))
            size += packed[0].nbytes + packed[1].nbytes + flat.nbytes + vf.nbytes
        if self._stack_bytes + size > COARSE_CACHE_BYTES:  # calibration grids come and go
            self._stack_cache.clear()
            self._stack_bytes = 0
        self._stack_cache[key] = chunks
        self._stack_bytes += size
        return chunks

    def _coarse_errors(self, state, hyps: list) -> np.ndarray:
        """`errors(state, hyps, refine=False)` for all hypotheses at once, bit for bit.

        Only the valid pixels of a hypothesis count, so one remap of the valid pixels' map
        entries of every hypothesis, packed together, gives what each hypothesis's own remap
        gives there: remap is pointwise (each output pixel depends on its own map entry only),
        and a valid pixel's bilinear neighbours outside the frame have weight 0, so the border
        mode does not matter (a constant border is twice as fast). The masked means are exact
        sums divided as cv2.mean divides (sum * (1 / count)): grey levels and their differences
        are integers, the texture is a multiple of 1/8, so every sum is exact in any order. The
        exposure gain is match_exposure's, per hypothesis."""
        a, b, af, tex, gain = state
        h, w = a.shape
        out = np.full(len(hyps), np.nan, dtype=np.float64)
        self.last_flows = [None] * len(hyps)
        lo, hi = gain / (1 + GAIN_BAND), gain * (1 + GAIN_BAND)
        for idx, px, py, flat, starts, _, vf, inv in self._stacked(hyps, h, w):
            n = len(flat)
            bw = cv2.remap(b, px, py, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT).reshape(-1)[:n]
            av = a.reshape(-1).take(flat)
            if self.exposure:  # match_exposure per hypothesis, on the pixels it shares
                ma = (np.add.reduceat(av, starts, dtype=np.int64) * inv).tolist()
                mb = (np.add.reduceat(bw, starts, dtype=np.int64) * inv).tolist()
                ends = [*starts[1:].tolist(), n]
                for j, s in enumerate(starts.tolist()):
                    if mb[j] < 1.0 or abs(ma[j] - mb[j]) < EXPOSURE_TOLERANCE:
                        continue
                    g = min(max(min(max(ma[j] / mb[j], 0.6), 1.6), lo), hi)
                    bw[s:ends[j]] = cv2.convertScaleAbs(bw[s:ends[j]], alpha=g).reshape(-1)
            res = np.add.reduceat(cv2.absdiff(bw, av).reshape(-1), starts, dtype=np.int64) * inv
            ta = (vf @ tex.reshape(-1).astype(vf.dtype, copy=False)).astype(np.float64) * inv
            out[idx] = res / (ta + TEXTURE_FLOOR)
        return out


def hypothesis_map(kind: str, p, x: np.ndarray, y: np.ndarray, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """Where each point (x, y) of the first frame should appear in the second under a hypothesis.

    ("zoom", z): forward step, expansion by z about the centre. ("shift", c): turn, image shift
    by c * width. ("yaw", (c, f, pitch)): turn, the exact rotation about the vertical of a
    pinhole camera with focal length f * width pitched by `pitch` radians (negative = down), by
    the angle that moves the image centre by c * width (content at the edges moves further than
    at the centre, and along curves when the camera looks down, as it does for a real turn).
    """
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    if kind == "shift":
        return x + np.float32(p * w), y
    if kind == "zoom":
        return (x - cx) * np.float32(p) + cx, (y - cy) * np.float32(p) + cy
    if kind == "yaw":
        c, fr, pitch = p if len(p) == 3 else (*p, 0.0)
        f = fr * w
        th = _yaw_angle(c, fr, pitch)
        # sp is the sine of the downward angle (pitch is negative looking down).
        cp, sp, ct, st = math.cos(pitch), math.sin(-pitch), math.cos(th), math.sin(th)
        xc, yc = x - cx, y - cy
        # Camera ray -> level frame (undo the downward pitch) -> yaw -> back -> project.
        X, Y, Z = xc, yc * cp + f * sp, -yc * sp + f * cp
        X, Z = X * ct + Z * st, -X * st + Z * ct
        yc2, zc2 = Y * cp - Z * sp, Y * sp + Z * cp
        zc2 = np.where(zc2 > 1e-3 * f, zc2, np.nan).astype(np.float32)  # behind the camera: no partner
        return (f * X / zc2 + cx).astype(np.float32), (f * yc2 / zc2 + cy).astype(np.float32)
    raise ValueError(f"unknown motion hypothesis {kind!r}")


def yaw_maps(params: list, x: np.ndarray, y: np.ndarray, w: int, h: int) -> tuple[np.ndarray, np.ndarray]:
    """`hypothesis_map("yaw", p, x, y, w, h)` for every p of a list at once: (K, ...) maps, the
    same numbers (each scalar enters the float32 arithmetic cast to float32, as there)."""
    cx, cy = (w - 1) / 2.0, (h - 1) / 2.0
    rows = []
    for p in params:
        c, fr, pitch = p if len(p) == 3 else (*p, 0.0)
        f = fr * w
        th = _yaw_angle(c, fr, pitch)
        cp, sp, ct, st = math.cos(pitch), math.sin(-pitch), math.cos(th), math.sin(th)
        rows.append((cp, sp, ct, st, f * sp, f * cp, 1e-3 * f, f))
    cp, sp, ct, st, fsp, fcp, near, f = np.array(rows, dtype=np.float32).T.reshape(8, -1, *([1] * x.ndim))
    xc, yc = x - cx, y - cy
    X, Y, Z = xc, yc * cp + fsp, -yc * sp + fcp
    X, Z = X * ct + Z * st, -X * st + Z * ct
    yc2, zc2 = Y * cp - Z * sp, Y * sp + Z * cp
    zc2 = np.where(zc2 > near, zc2, np.nan).astype(np.float32)
    return (f * X / zc2 + cx).astype(np.float32), (f * yc2 / zc2 + cy).astype(np.float32)


def _finite2(d: np.ndarray) -> np.ndarray:
    """np.isfinite(d).all(axis=2) of an (H, W, 2) array, without the slow reduction over its last axis."""
    return np.isfinite(d[..., 0]) & np.isfinite(d[..., 1])


def _nan_to(x: np.ndarray, value: float) -> np.ndarray:
    """np.nan_to_num(x, nan=value), without its cost where x is finite."""
    return x.copy() if np.isfinite(x).all() else np.nan_to_num(x, nan=value)


def _yaw_angle(c: float, fr: float, pitch: float) -> float:
    """The yaw that moves the image centre by c (fraction of width) for focal fr and the pitch."""
    # The centre moves by fr cos(p) sin(t) / (sin(p)^2 + cos(p)^2 cos(t)) = |c|, i.e.
    # a sin(t) - b cos(t) = d with a = fr cos(p), b = |c| cos(p)^2, d = |c| sin(p)^2.
    cp, sp, target = math.cos(pitch), math.sin(pitch), abs(c)
    a, b, d = fr * cp, target * cp * cp, target * sp * sp
    r = math.hypot(a, b)
    th = math.atan2(b, a) + math.asin(min(d / r, 1.0))
    return math.copysign(min(th, math.radians(89.0)), c)


def _median(x: np.ndarray) -> float:
    """np.median of a finite array, without its per-call overhead (called for every hypothesis)."""
    x = np.ravel(x)
    k = x.size // 2
    if x.size % 2:
        return float(np.partition(x, k)[k])
    part = np.partition(x, (k - 1, k))
    return float((part[k - 1] + part[k]) / x.dtype.type(2))


def _mean32(x: np.ndarray) -> np.float32:
    """``x.mean()`` of a 1-D float32 array without np.mean's per-call overhead: the same sum
    (np.add.reduce) divided by the same count the same way."""
    return x.dtype.type(np.add.reduce(x) / np.intp(x.size))


def _texture(img: np.ndarray) -> np.ndarray:
    """Local contrast (grey levels per pixel): the mean absolute image gradient. A uint8 image
    gives the same values as its float32 copy, from one cv2.spatialGradient (the same 3x3 Sobel
    and border, in exact integers)."""
    if img.dtype == np.uint8:
        dx, dy = cv2.spatialGradient(img)
        return (np.abs(dx) + np.abs(dy)).astype(np.float32) * np.float32(0.125)
    return (np.abs(cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3)) + np.abs(cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3))) * 0.125


def _mad(a: np.ndarray, b: np.ndarray) -> float:
    return float(cv2.absdiff(a, b).mean())


def match_exposure(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None, around: float | None = None) -> np.ndarray:
    """``b`` scaled to the mean brightness of ``a`` over ``mask`` (one gain for the whole frame).

    The scorer calls it per hypothesis, on the part of the view both frames share under it: a
    turn that brings a brighter wall into view does not count as an exposure change.

    A camera's auto exposure (or a flickering light) changes the brightness of the whole frame
    from one picture to the next; without this a brightness change outweighs the motion in
    every photometric residual. A change under EXPOSURE_TOLERANCE is left alone (a rendered
    or steady video is compared exactly as before). ``around``: the whole pair's gain, which
    the hypothesis's gain may differ from by at most GAIN_BAND (the exposure belongs to the
    frames, not to a hypothesis).
    """
    ma, mb = cv2.mean(a, mask=mask)[0], cv2.mean(b, mask=mask)[0]
    if mb < 1.0 or abs(ma - mb) < EXPOSURE_TOLERANCE:
        return b
    # A gain only (what an exposure change is): matching the contrast as well would stretch the
    # noise of a blank wall into texture.
    g = min(max(ma / mb, 0.6), 1.6)
    if around is not None:
        g = min(max(g, around / (1 + GAIN_BAND)), around * (1 + GAIN_BAND))
    return cv2.convertScaleAbs(b, alpha=g)


def calibrate_turn_shift(scorer, states: list, e_forward: np.ndarray, width: int) -> dict[str, Any]:
    """Estimate the turn shift c (fraction of width) from the pairs least explained by forward motion."""
    order = np.argsort(-np.nan_to_num(e_forward, nan=-1.0))
    cand = [int(i) for i in order[:CALIB_PAIRS] if np.isfinite(e_forward[i])]
    lo, hi = CALIB_SHIFTS
    step = 2.0 / width if width >= 40 else 1.0 / width  # two pixels: coarse pass, refined below
    grid = np.arange(lo, hi + 1e-9, step)
    votes: dict[int, float] = {}
    voters: list[tuple[int, float, int]] = []  # (pair, gain, grid index voted for)
    signs: dict[int, float] = {}  # +1: the voter's best shift moved content right (a left turn)
    rot_votes: dict[int, tuple[float, float, float, float]] = {}  # pair: (rotation residual at 48 px, |shift|, gain, residual)
    for i in cand:
        hyps = [("shift", s) for s in grid] + [("shift", -s) for s in grid]
        # Coarse pass without flow: a pure shift already lines up a turn pair near the right c.
        e = scorer.errors(states[i], hyps, refine=False)
        if not np.isfinite(e).any():
            continue
        k = int(np.nanargmin(e))
        e_k = scorer.errors(states[i], [hyps[k]])[0]
        if not np.isfinite(e_k):
            continue
        gain = (e_forward[i] - e_k) / max(e_forward[i], 1e-6)
        if gain <= 0.1:  # not clearly a turn: it should not pull c towards forward-motion noise
            continue
        votes[k % len(grid)] = votes.get(k % len(grid), 0.0) + gain
        voters.append((i, gain, k % len(grid)))
        signs[i] = 1.0 if k < len(grid) else -1.0
        flow = getattr(scorer, "last_flows", [None])[0]
        if flow is not None:  # rotation vs translation of the voter's whole image motion
            a = states[i][0]
            r = parallax_fit(displacement(*hyps[k], flow[0], a.shape[1], a.shape[0]), flow[1])
            rot_votes[i] = (r["rot"] * 48.0 / a.shape[1], abs(r["shift"]) / a.shape[1], gain, float(e_k))
    total = float(sum(votes.values()))
    if total < MIN_VOTES:
        return {"turn_shift": None, "votes": total, "voters": len(voters)}
    # Weighted mode with its two neighbours (a turn's shift can fall between grid points).
    weights = np.array([votes.get(j, 0.0) for j in range(len(grid))])
    smooth = np.convolve(weights, [1.0, 1.0, 1.0], mode="same")
    j = int(smooth.argmax())
    mode_info = {}
    if rot_votes:
        # Momentum leaves part of every turn in the next (forward) pair, so the votes show modes at
        # fractions of the turn; the commanded turn is the largest mode that holds a fair share of
        # the rotation-dominated votes (a slide along a wall or a repetitive texture spreads its
        # votes, and its motion is not a rotation, so it builds no such mode).
        rw = np.zeros(len(grid))
        vbin = {}
        for i, (rot, sh, g, _) in rot_votes.items():
            b = int(round((sh - lo) / step))
            if rot <= ROT_RESIDUAL_MAX and g >= ROT_GAIN_MIN and 0 <= b < len(grid):
                rw[b] += g
                vbin[i] = b
        rs = np.convolve(rw, [1.0, 1.0, 1.0], mode="same")
        peaks = [b for b in range(len(grid)) if rs[b] > 0 and rs[b] >= rs[max(b - 1, 0)] and rs[b] >= rs[min(b + 1, len(grid) - 1)]
                 and rs[b] >= MODE_SHARE * rs.max()]
        # A larger mode must explain its voters clearly better than the top mode does (either
        # sign): a texture that repeats across the frame lines a turn up at a second, wrong shift.
        # A mode well below the top one is what momentum leaves of a turn in the next pair, not the
        # turn: the top mode stands unless a mode within MODE_BELOW of it (or above) holds.
        peaks = [b for b in peaks if grid[b] >= MODE_BELOW * grid[j] and (
            b <= j or _beats_top(scorer, states, [i for i, v in vbin.items() if abs(v - b) <= 1], rot_votes, float(grid[j])))]
        if peaks:
            jr = max(peaks)
            mode_info = {"rotation_mode": round(float(grid[jr]), 4), "rotation_votes": round(float(rw.sum()), 3),
                         "top_mode": round(float(grid[j]), 4)}
            if jr > j:
                # A larger mode replaces the top one only where the top one is momentum's residue:
                # its voters then come right after a turn of the same sign by the larger shift. (A
                # texture alias of the true turn has no such order.)
                share = _residue_share(scorer, states, [i for i, _, b in voters if abs(b - j) <= 1], signs,
                                       float(grid[j]), float(grid[jr]))
                mode_info["residue_share"] = round(share, 3)
                if share < RESIDUE_SHARE:
                    jr = j
            if jr != j and rs[jr] >= MIN_VOTES / 2:
                if jr > j:
                    # The top mode is what momentum leaves of each turn in the next pair: it belongs
                    # to the forward moves, and the turns vary in size (a turn after a forward move
                    # rotates by less), from between the residue and the turn up (see label_pairs).
                    mode_info["momentum_residue"] = round(float(grid[j]), 4)
                    mode_info["turn_range"] = [round(math.sqrt(float(grid[j] * grid[jr])), 4), CALIB_SHIFTS[1]]
                j = jr
    sel = slice(max(j - 1, 0), j + 2)
    c = float((grid[sel] * weights[sel]).sum() / max(weights[sel].sum(), 1e-9))
    # Refine to one pixel on the voters that agree with the mode.
    # The strongest voters within a bin of the mode (turn pairs, not stray matches elsewhere).
    agree = [i for i, _, _ in sorted((v for v in voters if abs(v[2] - j) <= 1), key=lambda v: -v[1])][:20]
    fine = c + np.arange(-2, 3) / width
    fine = fine[fine > 0]
    if agree:
        acc = np.zeros(len(fine))
        for i in agree:
            e = scorer.errors(states[i], [("shift", s) for s in fine] + [("shift", -s) for s in fine])
            e = np.where(np.isfinite(e), e, np.inf)
            acc += np.minimum(e[: len(fine)], e[len(fine):])
        c = float(fine[int(acc.argmin())])
        best_shift = float(acc.min())
    out = {"turn_shift": round(c, 5), "votes": round(total, 3), "voters": len(voters), "turn_model": "shift", **mode_info}
    if agree:
        # The turn's image motion is not a pure shift: it grows towards the edges by an amount
        # set by the focal length. Pick the focal length (as a field of view) and pitch that
        # explain the same voters best, each with its own centre shift (c above, fitted as a pure
        # shift, overestimates it; keeping c for every lens favoured a too narrow lens, whose
        # turns then lost to forward on repetitive textures such as plank walls). The best lens
        # must then beat "shift" (infinite focal length) with flow, as the turns will be scored.
        sub = agree[:YAW_VOTERS]
        coarse = (np.inf, None, 0.0, c)
        lenses = [(fov, pitch) for fov in YAW_FOVS for pitch in YAW_PITCHES]
        fits = _fit_centre_shifts(scorer, states, sub, signs, c,
                                  [(0.5 / math.tan(math.radians(fov) / 2), math.radians(pitch)) for fov, pitch in lenses])
        for (fov, pitch), (cm, acc) in zip(lenses, fits, strict=True):
            if acc < coarse[0]:
                coarse = (acc, fov, pitch, cm)
        best = (best_shift * len(sub) / len(agree), None, 0.0, c)
        if coarse[1] is not None:
            fr = 0.5 / math.tan(math.radians(coarse[1]) / 2)
            acc = 0.0
            for i in sub:
                e = scorer.errors(states[i], [("yaw", (coarse[3] * signs[i], fr, math.radians(coarse[2])))])
                acc += float(e[0]) if np.isfinite(e[0]) else np.inf
            if acc < best[0]:
                best = (acc, *coarse[1:])
        if best[1] is not None:
            out.update(turn_shift=round(best[3], 5), turn_model="yaw", horizontal_fov=float(best[1]),
                       pitch=float(best[2]), focal=round(0.5 / math.tan(math.radians(best[1]) / 2), 5))
    return out


def _residue_share(scorer, states: list, pairs: list[int], signs: dict[int, float], c_top: float, c_mode: float) -> float:
    """Of the top mode's voters, the share whose previous pair is a turn of the same sign by the
    larger shift c_mode (explained by it better than by forward motion and by c_top)."""
    hits = total = 0
    for i in pairs:
        if i < 1 or states[i - 1] is None:
            continue
        sign = signs.get(i, 1.0)
        e = scorer.errors(states[i - 1], [("shift", sign * c_mode), ("shift", sign * c_top), ("zoom", FORWARD_ZOOMS[0])])
        total += 1
        hits += bool(np.isfinite(e[0]) and e[0] < np.nanmin(e[1:]))
    return hits / total if total else 0.0


def _beats_top(scorer, states: list, pairs: list[int], rot_votes: dict, c_top: float) -> bool:
    """Whether the voters of a larger rotation mode are explained clearly worse by the top mode's shift."""
    ratios = []
    for i in pairs:
        e = scorer.errors(states[i], [("shift", c_top), ("shift", -c_top)])
        if np.isfinite(e).any():
            ratios.append(rot_votes[i][3] / max(float(np.nanmin(e)), 1e-6))
    return bool(ratios) and float(np.median(ratios)) < ALIAS_RATIO


def _fit_centre_shift(scorer, states: list, pairs: list[int], signs: dict[int, float], c: float, fr: float,
                      pitch: float) -> tuple[float, float]:
    """The centre shift under the yaw model (fr, pitch) that lines up the voters' frames best.

    A pure shift fitted to a turn pair overestimates the image centre's motion (content near the
    edges moves further), by an amount that depends on the lens, so each lens is given its own
    centre shift. A turn in place is a rotation: no parallax, so the warp alone (no flow) should
    line the frames up, and its residual measures sub-pixel misfits that the flow would absorb.
    """
    return _fit_centre_shifts(scorer, states, pairs, signs, c, [(fr, pitch)])[0]


def _fit_centre_shifts(scorer, states: list, pairs: list[int], signs: dict[int, float], c: float,
                       lenses: list[tuple[float, float]]) -> list[tuple[float, float]]:
    """`_fit_centre_shift` for each lens (fr, pitch) of a list, the hypotheses of every lens
    scored in one call per pair (the same numbers, summed in the same order)."""
    def total(scales: list[np.ndarray]) -> np.ndarray:  # (lens, scale): the sum over the pairs
        acc = np.zeros((len(lenses), len(scales[0])))
        for i in pairs:
            hyps = [("yaw", (c * s * signs[i], fr, pitch)) for (fr, pitch), row in zip(lenses, scales, strict=True)
                    for s in row]
            e = scorer.errors(states[i], hyps, refine=False)
            acc += np.where(np.isfinite(e), e, np.inf).reshape(acc.shape)
        return acc

    # Coarse to fine: the scale grid, then half a grid step either side of its best point.
    grid = YAW_SHIFT_SCALES
    acc = total([grid] * len(lenses))
    best = [int(k) for k in acc.argmin(axis=1)]
    half = (grid[1] - grid[0]) / 2
    fine = [np.array([grid[k] - half, grid[k] + half]) for k in best]
    acc_fine = total(fine)
    out = []
    for j, k in enumerate(best):
        scales, e = np.r_[grid[k], fine[j]], np.r_[acc[j, k], acc_fine[j]]
        m = int(e.argmin())
        out.append((float(c * scales[m]), float(e[m])))
    return out


def turn_hypotheses(calib: dict[str, Any]) -> list[tuple[str, Any]]:
    """The calibrated (left, right) turn hypotheses of a video."""
    c = calib["turn_shift"]
    if calib.get("turn_model") == "yaw":
        pitch = math.radians(calib.get("pitch", 0.0))
        return [("yaw", (c, calib["focal"], pitch)), ("yaw", (-c, calib["focal"], pitch))]
    return [("shift", c), ("shift", -c)]


def _turn_maker(calib: dict[str, Any]):
    """Turn hypotheses of any size with the video's turn model (its lens, or a pure shift)."""
    left = turn_hypotheses(calib)[0]
    if left[0] == "yaw":
        return lambda s: ("yaw", (float(s), left[1][1], left[1][2]))
    return lambda s: ("shift", float(s))


def sized_turns(scorer, state, calib: dict[str, Any], width: int, signs=(1.0, -1.0)) -> list[tuple[str, Any]]:
    """The (left, right) turn hypotheses of one pair of a video whose turns vary in size.

    Partial turns and momentum (part of a turn lands in the next pair) give a video turns of
    several sizes: each pair gets the turn of each sign in ``turn_range`` that lines its frames up
    best on the warp alone (no flow: cheap). ``signs``: the turn directions wanted (+1 left)."""
    lo, hi = calib["turn_range"]
    step = 2.0 / width
    shifts = np.arange(lo, hi + 1e-9, step)
    make, fallback = _turn_maker(calib), dict(zip((1.0, -1.0), turn_hypotheses(calib), strict=True))
    # Every other grid point, then the two beside the best (the residual is smooth in the size);
    # each pass scores both signs in one call (each hypothesis is scored on its own).
    coarse = shifts[::2]
    e_all = scorer.errors(state, [make(sign * s) for sign in signs for s in coarse], refine=False)
    bests, nears = {}, []
    for j, sign in enumerate(signs):
        e = e_all[j * len(coarse):(j + 1) * len(coarse)]
        if np.isfinite(e).any():
            best = float(coarse[int(np.nanargmin(e))])
            near = [s for s in (best - step, best + step) if lo - 1e-9 <= s <= hi + 1e-9]
            bests[j] = (best, float(np.nanmin(e)), near, len(nears))
            nears += [make(sign * s) for s in near]
    e_near = scorer.errors(state, nears, refine=False) if nears else np.zeros(0)
    out = []
    for j, sign in enumerate(signs):
        if j not in bests:
            out.append(fallback[sign])
            continue
        best, e_best, near, at = bests[j]
        cands = [best, *near]
        errs = np.r_[e_best, e_near[at:at + len(near)]]
        errs = np.where(np.isfinite(errs), errs, np.inf)
        out.append(make(sign * cands[int(np.argmin(errs))]))
    return out


def relabel_residues(scorer, states: list, actions: np.ndarray, confidence: np.ndarray, errors: np.ndarray,
                     tau: float, calib: dict[str, Any], width: int) -> dict[str, Any]:
    """In a video whose turns carry momentum, relabel (in place, in order) as MoveForward the turns
    that are what the previous turn left: right after a turn, a rotation of that turn's sign smaller
    than the turn (searched by the pixel, with flow at the best) that explains the pair better
    than its turns do. Only the pair after a turn can hold a residue, so a small turn after a
    forward move stays a turn. Confidence: the forward hypothesis's softmax weight."""
    # Between the residue and the turn (geometric mean): a turn right after a forward move still
    # rotates by most of its angle.
    split = math.sqrt(calib["momentum_residue"] * calib["turn_shift"])
    small = np.arange(1.0 / width, split, 1.0 / width)
    make = _turn_maker(calib)
    done = 0
    for t in range(1, len(actions) if len(small) else 0):
        if states[t] is None or actions[t] == Action.MOVE_FORWARD or actions[t - 1] == Action.MOVE_FORWARD:
            continue
        sign = _shift_sign(actions[t - 1])
        hyps = [make(sign * s) for s in small]
        e = scorer.errors(states[t], hyps, refine=False)
        if not np.isfinite(e).any():
            continue
        r = scorer.errors(states[t], [hyps[int(np.nanargmin(e))]])[0] + calib.get("warp_weight", 0.0) * float(np.nanmin(e))
        if np.isfinite(r) and r < np.nanmin(errors[t, 1:]):
            errors[t, 0] = min(errors[t, 0], r) if np.isfinite(errors[t, 0]) else r
            actions[t] = Action.MOVE_FORWARD
            confidence[t] = float(hypothesis_weights(errors[t], tau)[0])
            done += 1
    return {"residues_relabelled": done}


def _turn_size(hyp) -> float:
    return abs(hyp[1][0]) if hyp[0] == "yaw" else abs(hyp[1])


def _shift_sign(action) -> float:
    """The sign of a turn's image shift: a left turn moves the content right (+)."""
    return 1.0 if action == Action.TURN_LEFT else -1.0


def momentum_from_runs(scorer, states: list, actions: np.ndarray, turn_flows: dict, calib: dict[str, Any],
                       width: int) -> dict[str, Any]:
    """Whether a video's turns carry momentum, from its labels and each turn's own size.

    A turn that carries momentum leaves a small rotation of the same sign in the next pair: that
    pair is labelled a last, much smaller turn of the run (under RESIDUE_RATIO of the run's
    largest), or, if labelled forward, a small same-sign shift (under RESIDUE_RATIO of the
    run's last turn, searched by the pixel) explains it better than no motion does. Where at least
    RESIDUE_RUN_SHARE of the video's runs of turns (at least RESIDUE_RUNS runs) end that way, the
    video has momentum; the median size of those small rotations is returned as "residue"."""
    turned = [t for t in turn_flows if actions[t] != Action.MOVE_FORWARD]
    # The video has one turn size so far: measure each turn's own (on the warp alone: cheap).
    probe = {**calib, "turn_range": [TURN_RANGE_FROM * calib["turn_shift"], CALIB_SHIFTS[1]]}
    sizes = {t: _turn_size(sized_turns(scorer, states[t], probe, width, (_shift_sign(actions[t]),))[0]) for t in turned}
    runs, run = [], []
    for t in range(len(actions) + 1):
        if t in sizes and run and actions[t] == actions[run[-1]] and t == run[-1] + 1:
            run.append(t)
            continue
        if run:
            runs.append(run)
        run = [t] if t in sizes else []
    small = []
    for r in runs:
        sign = _shift_sign(actions[r[0]])
        if len(r) >= 2 and sizes[r[-1]] < RESIDUE_RATIO * max(sizes[t] for t in r[:-1]):
            small.append(sizes[r[-1]])
            continue
        t = r[-1] + 1
        if t >= len(states) or states[t] is None:
            continue
        shifts = [sign * x for x in np.arange(1.0, RESIDUE_RATIO * sizes[r[-1]] * width, 1.0) / width]
        if not shifts:
            continue
        coarse = scorer.errors(states[t], [("shift", x) for x in shifts], refine=False)  # the warp alone
        if not np.isfinite(coarse).any():
            continue
        best = shifts[int(np.nanargmin(coarse))]
        e = scorer.errors(states[t], [("zoom", FORWARD_ZOOMS[0]), ("shift", best)])
        if np.isfinite(e[1]) and e[1] < RESIDUE_GAIN * e[0]:
            small.append(abs(best))
    share = len(small) / len(runs) if runs else 0.0
    found = len(runs) >= RESIDUE_RUNS and share >= RESIDUE_RUN_SHARE
    return {"share": round(share, 3), "residue": round(float(np.median(small)), 4) if found else None}


def static_flags(frames: list[np.ndarray]) -> np.ndarray:
    """(N-1,) bool: adjacent grey frames that are (almost) the same picture (a blocked move)."""
    # Raw frames, no exposure matching: a turn in front of a blank wall changes little but the
    # brightness, and must not be called "the same picture" (a flickering blocked move goes to the
    # hypotheses instead, where forward explains it).
    return np.array([_mad(frames[t], frames[t + 1]) < STATIC_MAD for t in range(len(frames) - 1)], dtype=bool)


def label_pairs(frames: list[np.ndarray], scorer, static_frames: list[np.ndarray] | None = None):
    """Label every adjacent pair of grayscale frames; returns (actions, confidence, PairDetails).

    `static_frames` (same length) are the small frames used for the no-motion test; by
    default `frames` themselves.

    The BLAS library runs one thread meanwhile: its problems here are small (a least-squares
    fit of a few thousand points), where more threads only spend CPU time waking up.
    """
    with _one_blas_thread():
        return _label_pairs(frames, scorer, static_frames)


def _one_blas_thread():
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # pragma: no cover - a dependency of scikit-learn
        from contextlib import nullcontext

        return nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


def _label_pairs(frames: list[np.ndarray], scorer, static_frames: list[np.ndarray] | None = None):
    n = len(frames) - 1
    small = static_frames if static_frames is not None else frames
    width = frames[0].shape[1]
    static = static_flags(small)
    errors = np.full((n, 3), np.nan)
    states: list = [None] * n
    near = [("zoom", FORWARD_ZOOMS[0])]
    far = [("zoom", z) for z in FORWARD_ZOOMS[1:]]
    zoomed = np.zeros(n, dtype=bool)
    best_zoom = np.full(n, FORWARD_ZOOMS[0])  # the zoom that explains each pair best (the slide test)

    def add_zooms(t: int) -> None:
        # The stronger zooms only matter where forward motion is not already the best explanation.
        if not zoomed[t]:
            e = np.r_[errors[t, 0], scorer.errors(states[t], far)]
            if np.isfinite(e).any():
                k = int(np.nanargmin(e))
                errors[t, 0] = e[k]
                best_zoom[t] = FORWARD_ZOOMS[k]  # e[0] is the plain zoom, FORWARD_ZOOMS[0]
            zoomed[t] = True

    means = np.array([float(f.mean()) for f in small])
    jitter = np.abs(np.diff(means)) / np.maximum(means[:-1], 1.0)
    jitter = float(np.median(jitter[~static])) if (~static).any() else 0.0
    if hasattr(scorer, "exposure"):
        scorer.exposure = jitter > EXPOSURE_JITTER
    for t in range(n):
        if static[t]:
            continue
        states[t] = scorer.prepare(frames[t], frames[t + 1])
        errors[t, 0] = scorer.errors(states[t], near)[0]
    # Candidates for calibration are chosen on the plain forward residual, then scored fully.
    order = np.argsort(-np.nan_to_num(errors[:, 0], nan=-1.0))[:CALIB_PAIRS]
    for t in order:
        if states[t] is not None:
            add_zooms(int(t))
    e_fwd = np.where(zoomed, errors[:, 0], np.nan)
    calib = calibrate_turn_shift(scorer, states, e_fwd, width)
    turns = turn_hypotheses(calib) if calib["turn_shift"] is not None else None
    # pair: (its left and right turn hypotheses, the flow left after each) for the slide test
    turn_flows: dict[int, tuple[list, list]] = {}

    def score(pairs) -> None:
        for t in pairs:
            if turns is not None:
                hyps = sized_turns(scorer, states[t], calib, width) if calib.get("turn_range") else turns
                errors[t, 1:] = scorer.errors(states[t], hyps)
                turn_flows[t] = (hyps, list(getattr(scorer, "last_flows", [None, None])))
            if not np.isfinite(errors[t, 0]) or np.nanmin(errors[t]) < errors[t, 0]:
                add_zooms(t)

    moving = [t for t in range(n) if not static[t]]
    score(moving)
    # a dense flow's residual gets the warp alone beside it (keypoint matching has no flow to add)
    flow_free = FLOW_FREE_WEIGHT > 0 and turns is not None and isinstance(scorer, DenseScorer)

    def add_warp_alone() -> np.ndarray:
        """The decision's evidence (`with_warp_alone`) into ``errors``; returns the flow's own residuals."""
        flow = errors.copy()
        errors[:], calib["warp_weight"] = with_warp_alone(flow, warp_alone(scorer, states, turn_flows, turns, moving), static)
        return flow

    if flow_free:
        flow_errors = add_warp_alone()
    actions, confidence, tau = decide(errors, static)
    if turns is not None and not calib.get("momentum_residue"):
        # Momentum the calibration did not see (its residues were not among the candidates, or
        # the video's turn and the turn after a forward move made one vote mode).
        residue = momentum_from_runs(scorer, states, actions, turn_flows, calib, width)
        calib["residues_after_runs"] = residue["share"]
        if residue["residue"] is not None:
            # Its turns vary in size, from between the residue and the turn up: score them again.
            calib["momentum_residue"] = residue["residue"]
            split = math.sqrt(residue["residue"] * calib["turn_shift"])
            calib["turn_range"] = [round(split, 4), CALIB_SHIFTS[1]]
            if flow_free:
                errors[:] = flow_errors
            score(moving)
            if flow_free:
                flow_errors = add_warp_alone()
            actions, confidence, tau = decide(errors, static)
    if calib.get("momentum_residue"):
        calib.update(relabel_residues(scorer, states, actions, confidence, errors, tau, calib, width))
    if turns is not None:
        own = None
        if flow_free:
            own = (decide(flow_errors, static)[0], flow_errors)
        calib.update(relabel_slides(actions, confidence, errors, tau, turn_flows, width, frames[0].shape[0],
                                    scorer=scorer, states=states, best_zoom=best_zoom, share_from=own,
                                    calib=calib))
        repeated = np.array([float(np.count_nonzero(small[t] == small[t + 1])) / small[t].size for t in range(n)])
        calib.update(relabel_after_blocks(actions, confidence, errors, static, tau, repeated))
        calib["frozen_run_turns_flipped"] = run_turn_directions(scorer, states, actions, confidence, errors, static,
                                                                calib)
        calib["turned_by_share"] = turns_by_share(scorer, states, actions, confidence, errors, tau, turn_flows,
                                                  best_zoom, calib)
        calib.update(self_train(actions, confidence, errors, static, tau, repeated, best_zoom, calib))
    calib["temperature"] = round(tau, 4)
    calib["exposure_jitter"] = round(jitter, 4)
    calib["exposure_matched"] = bool(getattr(scorer, "exposure", False))
    features = {"best_zoom": best_zoom}
    if turns is not None:
        features["repeated"] = repeated
    return actions, confidence, PairDetails(errors=errors, static=static, calibration=calib, features=features)


HYPOTHESIS_ACTIONS = np.array([Action.MOVE_FORWARD, Action.TURN_LEFT, Action.TURN_RIGHT], dtype=np.int64)


def warp_alone(scorer, states: list, turn_flows: dict, turns: list, moving: list[int]) -> np.ndarray:
    """(N, 3) residuals of forward (the best of FORWARD_ZOOMS) and the pair's left and right turn
    hypotheses on the warp alone, without the flow; nan where not scored."""
    out = np.full((len(states), 3), np.nan)
    zooms = [("zoom", z) for z in FORWARD_ZOOMS]
    for t in moving:
        if states[t] is None:
            continue
        hyps = turn_flows[t][0] if t in turn_flows else turns
        e = scorer.errors(states[t], [*zooms, *hyps], refine=False)
        f = e[:len(zooms)]
        out[t, 0] = np.nanmin(f) if np.isfinite(f).any() else np.nan
        out[t, 1:] = e[len(zooms):]
    return out


def with_warp_alone(flow_errors: np.ndarray, warp_errors: np.ndarray, static: np.ndarray) -> tuple[np.ndarray, float]:
    """The decision's evidence: the residual after the flow plus FLOW_FREE_WEIGHT times the
    residual of the warp alone, scaled to the flow's units by the ratio of the two's medians of the
    best hypothesis over the moving pairs. Where the warp alone could not score a hypothesis the
    flow's residual stands alone (scaled as if the warp alone matched it)."""
    out = flow_errors.copy()
    ef = np.where(np.isfinite(flow_errors), flow_errors, np.inf).min(axis=1)
    ew = np.where(np.isfinite(warp_errors), warp_errors, np.inf).min(axis=1)
    both = ~static & np.isfinite(ef) & np.isfinite(ew)
    if not both.any():
        return out, 0.0
    scale = float(np.median(ef[both])) / max(float(np.median(ew[both])), 1e-9)
    w = round(FLOW_FREE_WEIGHT * scale, 6)
    ok = np.isfinite(flow_errors) & np.isfinite(warp_errors)
    out[ok] = flow_errors[ok] + w * warp_errors[ok]
    alone = np.isfinite(flow_errors) & ~np.isfinite(warp_errors)
    out[alone] = flow_errors[alone] * (1.0 + FLOW_FREE_WEIGHT)
    return out, w


def hypothesis_weights(errors: np.ndarray, tau: float) -> np.ndarray:
    """Softmax weights (..., 3) of the forward / left / right hypotheses from their residuals
    (nan: not scored, weight 0) at temperature tau; what `decide` calls a label's confidence."""
    e = np.where(np.isfinite(errors), errors, np.inf)
    p = np.exp(-(e - e.min(axis=-1, keepdims=True)) / tau)
    return p / p.sum(axis=-1, keepdims=True)


def static_runs(static: np.ndarray) -> list[tuple[int, int]]:
    """(first pair, length) of every run of no-motion pairs."""
    edges = np.flatnonzero(np.diff(np.r_[0, static.astype(np.int8), 0]))
    return [(int(a), int(b - a)) for a, b in zip(edges[::2], edges[1::2], strict=True)]


def block_length(runs: list[tuple[int, int]]) -> int:
    """No-motion pairs one blocked move spans (the video's frames per step): the median length
    of its `static_runs`."""
    return int(np.median([n for _, n in runs])) if runs else 1


def relabel_after_blocks(actions: np.ndarray, confidence: np.ndarray, errors: np.ndarray, static: np.ndarray,
                         tau: float, repeated: np.ndarray | None = None) -> dict[str, Any]:
    """Where the video turns after it is blocked (see BLOCK_TURN_SHARE), relabel in place the
    unsure MoveForward labels of the first moving pair after each no-motion pair as the better
    turn. Facing the wall it bumped into, a turn slides a near, plain wall sideways, which a zoom
    plus a little flow explains about as well. Confidence: the turn's softmax weight.
    ``repeated``: per pair, the share of pixels the second frame repeats exactly; a forward label
    there counts as unsure, whatever its confidence (see REPEATED_SHARE).

    A blocked move spans as many no-motion pairs as the video has frames per step (the median
    length of its no-motion runs); the pairs of a longer run beyond those are turns the picture did
    not show (a codec repeating the frame of a turn in front of a plain wall), labelled as the turn
    that follows the run, with confidence 0.5: the walk's pattern, not the pixels, says so."""
    runs = static_runs(static)
    block = block_length(runs)
    after = np.array([a + n for a, n in runs if a + n < len(static)], dtype=np.int64)
    plain = np.array([a + n for a, n in runs if a + n < len(static) and n <= block], dtype=np.int64)
    def scored(idx: np.ndarray) -> np.ndarray:  # the pairs whose turns could be scored
        return idx[np.isfinite(errors[idx, 1:]).any(axis=1)]

    frozen = np.zeros(len(static), bool) if repeated is None else np.asarray(repeated) >= REPEATED_SHARE
    sure = scored(plain)[(confidence[scored(plain)] >= BLOCK_SURE) & ~frozen[scored(plain)]]
    share = float((actions[sure] != Action.MOVE_FORWARD).mean()) if len(sure) else 0.0
    info = {"turns_after_blocks": round(share, 4), "block_turns_relabelled": 0, "repeated_block_turns": 0,
            "unseen_turns": 0}
    if len(sure) < BLOCK_MIN or share < BLOCK_TURN_SHARE:
        return info
    moved = scored(after)
    unsure = moved[(actions[moved] == Action.MOVE_FORWARD) & ((confidence[moved] < BLOCK_SURE) | frozen[moved])]
    info["repeated_block_turns"] = int((confidence[unsure] >= BLOCK_SURE).sum())
    for t in unsure:
        p = hypothesis_weights(errors[t], tau)
        k = 1 + int(np.argmax(p[1:]))
        actions[t] = HYPOTHESIS_ACTIONS[k]
        confidence[t] = float(p[k])
    info["block_turns_relabelled"] = len(unsure)
    for a, n in runs:
        nxt = a + n
        if n > block and nxt < len(static) and actions[nxt] != Action.MOVE_FORWARD:
            actions[a + block:nxt] = actions[nxt]
            confidence[a + block:nxt] = 0.5
            info["unseen_turns"] += n - block
    return info


def multi_turn_shift(calib: dict[str, Any], m: int) -> float | None:
    """The centre shift (fraction of width) of m of the video's calibrated turns taken at once;
    None where that leaves no shared view (an 80 degree yaw or more, a shift of a whole width)."""
    c = calib["turn_shift"]
    if calib.get("turn_model") != "yaw":
        return m * c if m * c < 1.0 else None
    fr, pitch = calib["focal"], math.radians(calib.get("pitch", 0.0))
    th = m * abs(_yaw_angle(c, fr, pitch))
    if th >= math.radians(80.0):
        return None
    cp, sp = math.cos(pitch), math.sin(pitch)
    return fr * cp * math.sin(th) / (sp * sp + cp * cp * math.cos(th))


def run_turn_directions(scorer, states: list, actions: np.ndarray, confidence: np.ndarray, errors: np.ndarray,
                        static: np.ndarray, calib: dict[str, Any]) -> int:
    """Give each run of no-motion pairs longer than a block that `relabel_after_blocks` filled
    with the turn after it (its extra pairs: turns a codec froze, calib["unseen_turns"]) the turn
    direction whose turns of every size from one to (the extra pairs + 1) fit the pair after the
    run best together: the sum of their residuals, sizes that leave no shared view left out. The
    frozen turns' motion lands in that pair, in part (the codec delivers some of it later still),
    so its single turn alone is a weak witness of the direction (a plain wall, a few grey levels).
    Relabels in place the turn after the run and the run's extra pairs where that direction
    differs, with confidence 0.5 (the walk's pattern and a close call). A blocked move spans a
    block, so a video whose runs are all one block long (our houses) is never touched. Returns
    how many runs changed direction."""
    if not calib.get("unseen_turns"):
        return 0
    runs = static_runs(static)
    block = block_length(runs)
    flipped = 0
    make = _turn_maker(calib)
    for a, n in runs:
        q = a + n
        if n <= block or q >= len(static) or states[q] is None or actions[q] == Action.MOVE_FORWARD:
            continue
        total = np.array(errors[q, 1:], dtype=np.float64)
        for m in range(2, n - block + 2):
            s = multi_turn_shift(calib, m)
            e = scorer.errors(states[q], [make(s), make(-s)]) if s is not None else np.full(2, np.nan)
            if not np.isfinite(e).all():
                break
            if calib.get("warp_weight"):
                e = e + calib["warp_weight"] * scorer.errors(states[q], [make(s), make(-s)], refine=False)
            total += e
        if not np.isfinite(total).all():
            continue
        turn = HYPOTHESIS_ACTIONS[1 + int(np.argmin(total))]
        if turn != actions[q]:
            actions[a + block:q + 1] = turn
            confidence[a + block:q + 1] = 0.5
            flipped += 1
    return flipped


def turns_by_share(scorer, states: list, actions: np.ndarray, confidence: np.ndarray, errors: np.ndarray, tau: float,
                   turn_flows: dict, best_zoom: np.ndarray, calib: dict[str, Any]) -> int:
    """In a video that does not slide (calib["slide_share"] under SLIDE_VIDEO_SHARE), relabel in
    place as the better turn the forward labels under TURN_SHARE_SURE whose changed, textured
    pixels the turn explains better than forward for all but FORWARD_SHARE_MAX of them (see
    `forward_share`). Confidence: the turn's softmax weight, at most TURN_SHARE_SURE (a slide the
    first slide test relabelled forward may have a turn of higher weight: still a close call).
    Returns how many."""
    if (calib.get("slide_share") or 0.0) >= SLIDE_VIDEO_SHARE:
        return 0
    done = 0
    for t in np.flatnonzero((actions == Action.MOVE_FORWARD) & (confidence < TURN_SHARE_SURE)):
        if t not in turn_flows or states[t] is None or not np.isfinite(errors[t, 1:]).any():
            continue
        k = int(np.nanargmin(np.where(np.isfinite(errors[t, 1:]), errors[t, 1:], np.inf)))
        if forward_share(scorer, states[t], turn_flows[t][1][k], best_zoom[t]) < FORWARD_SHARE_MAX:
            p = hypothesis_weights(errors[t], tau)
            actions[t], confidence[t] = HYPOTHESIS_ACTIONS[1 + k], min(float(p[1 + k]), TURN_SHARE_SURE)
            done += 1
    return done


def self_training_features(actions: np.ndarray, confidence: np.ndarray, errors: np.ndarray, static: np.ndarray,
                           tau: float, repeated: np.ndarray, best_zoom: np.ndarray) -> np.ndarray:
    """(N-1, F) per-pair features of the second stage (see SELF_SURE): nothing but what the rule
    computed, no ground truth."""
    n = len(actions)
    e = np.where(np.isfinite(errors), errors, np.inf)
    best = e.min(axis=1)
    ok = np.isfinite(best)
    margins = np.full((n, 3), SELF_MARGIN_CLIP)
    if ok.any():
        margins[ok] = np.clip((e[ok] - best[ok, None]) / max(tau, 1e-9), 0.0, SELF_MARGIN_CLIP)
    moving = ok & ~static
    median = float(np.median(best[moving])) if moving.any() else 1.0
    level = np.zeros(n)
    level[ok] = np.log(best[ok] / max(median, 1e-9) + 1e-3)
    labels = np.where(static, 3, actions)  # 0-2 the actions, 3 a no-motion pair
    cols = [margins, level[:, None], np.asarray(repeated, float)[:, None], np.asarray(best_zoom, float)[:, None] - 1.0]
    for off in [o for o in range(-SELF_CONTEXT, SELF_CONTEXT + 1) if o]:
        idx = np.arange(n) + off
        inside = (idx >= 0) & (idx < n)
        onehot = np.zeros((n, 5))
        onehot[inside, labels[idx[inside]]] = 1.0
        onehot[~inside, 4] = 1.0  # before the first or after the last pair
        sure = np.zeros((n, 1))
        sure[inside, 0] = confidence[idx[inside]]
        cols += [onehot, onehot[:, :4] * sure]
    since, until = np.full(n, 5.0), np.full(n, 5.0)
    last = -10
    for t in range(n):
        last = t if static[t] else last
        since[t] = min(5, t - last)
    nxt = n + 10
    for t in range(n - 1, -1, -1):
        nxt = t if static[t] else nxt
        until[t] = min(5, nxt - t)
    cols += [since[:, None] / 5.0, until[:, None] / 5.0]
    return np.hstack(cols)


def self_train(actions: np.ndarray, confidence: np.ndarray, errors: np.ndarray, static: np.ndarray, tau: float,
               repeated: np.ndarray, best_zoom: np.ndarray, calib: dict[str, Any]) -> dict[str, Any]:
    """The second stage (see SELF_SURE), in a video that neither slides nor carries momentum: fit a
    logistic regression on this video's confident moving pairs and relabel, in place, the decision's close calls it puts elsewhere with
    probability >= SELF_PROB. A relabelled pair keeps its confidence (still a close call).
    Returns what it did: `self_training_pairs` (pairs fitted on, 0: not run), `self_training_candidates`
    and `self_training_relabelled`."""
    out = {"self_training_pairs": 0, "self_training_candidates": 0, "self_training_relabelled": 0}
    if (calib.get("slide_share") or 0.0) >= SLIDE_VIDEO_SHARE or calib.get("momentum_residue"):
        return out
    e = np.where(np.isfinite(errors), errors, np.inf)
    scored = np.isfinite(e).any(axis=1) & ~static
    best = np.where(scored, e.argmin(axis=1), -1)
    train = scored & (confidence >= SELF_SURE)
    cand = scored & (confidence < SELF_UNSURE) & (HYPOTHESIS_ACTIONS[np.maximum(best, 0)] == actions)
    counts = np.bincount(actions[train], minlength=3)
    if not cand.any() or (counts < SELF_MIN_CLASS).any():
        return out
    from sklearn.linear_model import LogisticRegression
    from sklearn.preprocessing import StandardScaler

    x = self_training_features(actions, confidence, errors, static, tau, repeated, best_zoom)
    scaler = StandardScaler().fit(x[train])
    model = LogisticRegression(max_iter=1000).fit(scaler.transform(x[train]), actions[train])
    prob = model.predict_proba(scaler.transform(x[cand]))
    pick = model.classes_[prob.argmax(axis=1)]
    idx = np.flatnonzero(cand)
    change = (prob.max(axis=1) >= SELF_PROB) & (pick != actions[idx])
    actions[idx[change]] = pick[change]
    out.update(self_training_pairs=int(train.sum()), self_training_candidates=int(cand.sum()),
               self_training_relabelled=int(change.sum()))
    return out


def forward_share(scorer, state, turn_flow: tuple, zoom: float) -> float:
    """The share of a pair's textured pixels (above its median texture, and changed between the
    frames) that the forward move (zoom + flow) explains better than its turn hypothesis (whose
    flow, valid mask and per-pixel residual are ``turn_flow``). A turn moves the whole view, so the forward move wins few pixels;
    a slide along a wall leaves the far end where it was, and forward wins those."""
    scorer.errors(state, [("zoom", zoom)])
    fwd = scorer.last_flows[0]
    if fwd is None or turn_flow is None:
        return 0.0
    a, b, _, tex, _ = state
    # Pixels the second frame repeats exactly say nothing about the motion: a codec's skipped
    # blocks (at H.264 crf 42 a third of a turn's pixels), which would pass for a slide's far end.
    m = turn_flow[1] & fwd[1] & (tex > np.median(tex)) & (a != b)
    return float((fwd[2][m] < turn_flow[2][m]).mean()) if m.sum() >= 12 else 0.0


def relabel_slides(actions: np.ndarray, confidence: np.ndarray, errors: np.ndarray, tau: float, turn_flows: dict,
                   width: int, height: int, scorer, states: list, best_zoom: np.ndarray,
                   share_from: tuple[np.ndarray, np.ndarray] | None = None,
                   calib: dict[str, Any] | None = None) -> dict[str, Any]:
    """Relabel, in place, the turns that moved with parallax as MoveForward (see SLIDE_ROTATION
    and SLIDE_LENS_RATIO).

    A turn's image motion is the same at every depth; a sideways slide along a wall moves the
    near wall more than the far end of the corridor, which the calibrated turn hypothesis plus
    a little flow can still line up photometrically. `parallax_fit` measures how far the whole
    motion is from a pure rotation; the video's own median over its turns says what a turn
    leaves (flow noise, lens), so the test needs no threshold in pixels. A milder misfit counts
    where the forward move also explains much of the view better (`forward_share`). Where the
    calibration found the lens, `lens_rotation_residual` asks more: the motion of that lens
    rotated, only the angle free (a wall slid past at a slant moves the view almost uniformly,
    which a free rotation polynomial fits and a wide lens's rotation cannot). These milder tests
    hold only in a video that slides (SLIDE_VIDEO_SHARE of its turns pass a test; recorded as
    ``slide_share``). A relabelled pair's confidence is the forward hypothesis's softmax weight:
    it was a close call.

    In a video that slides and whose turns are of one size (``calib`` without ``turn_range``), an
    unsure turn whose best size on the warp alone is not the video's turn, and that forward explains
    about as well, is a slide too (SLIDE_SIZE_BAND, SLIDE_SIZE_FORWARD; ``slides_by_size``).

    ``share_from``: (actions, errors) of the flow's own decision (see FLOW_FREE_WEIGHT): whether
    the video slides is measured on the turns the flow's residuals label, a property of the video
    that the decision's evidence should not move."""
    rot_of, lens_of, lens_cache, shares = {}, {}, {}, {}

    def fits(t: int, k: int) -> None:
        if (t, k) in rot_of:
            return
        hyps, flows = turn_flows[t]
        flow = flows[k]  # None where the hypothesis could not be scored
        rot_of[(t, k)] = lens_of[(t, k)] = None
        if flow is not None:
            d = displacement(*hyps[k], flow[0], width, height)
            rot_of[(t, k)] = parallax_fit(d, flow[1])["rot"] * 48.0 / width
            if hyps[k][0] == "yaw":
                lens_of[(t, k)] = lens_rotation_residual(d, flow[1], hyps[k], width, height, lens_cache) * 48.0 / width

    def share(t: int, k: int) -> float:  # computed once, when a test needs it
        if (t, k) not in shares:
            shares[(t, k)] = forward_share(scorer, states[t], turn_flows[t][1][k], float(best_zoom[t]))
        return shares[(t, k)]

    def classify(acts: np.ndarray, errs: np.ndarray):
        rot, lens = {}, {}
        for t in turn_flows:
            if acts[t] == Action.MOVE_FORWARD:
                continue
            k = int(acts[t]) - 1
            fits(t, k)
            if rot_of[(t, k)] is not None:
                rot[t] = rot_of[(t, k)]
                if lens_of[(t, k)] is not None:
                    lens[t] = lens_of[(t, k)]
        if len(rot) < 8:  # too few turns to say what a turn leaves
            return None
        median = float(np.nanmedian(list(rot.values())))
        lens_median = float(np.nanmedian(list(lens.values()))) if lens else float("nan")
        strict, mild = [], []  # the plain rotation misfit with forward a close second; the milder tests
        for t, r in rot.items():
            m = lens.get(t, float("nan"))
            k = int(acts[t]) - 1
            # a motion far from any rotation of the lens may have forward a more distant second
            strong = m > SLIDE_LENS_RATIO * r and m > SLIDE_LENS_STRONG * lens_median
            close = errs[t, 0] < SLIDE_FORWARD * errs[t, int(acts[t])]
            if not close and not (strong and errs[t, 0] < SLIDE_FORWARD_STRONG * errs[t, int(acts[t])]):
                continue  # forward motion is no close second
            if close and r > SLIDE_ROTATION * median:
                strict.append(t)
            elif r > SLIDE_ROTATION * median or (r > SLIDE_SHARE_ROTATION * median and share(t, k) > SLIDE_SHARE):
                mild.append(t)
            elif m > SLIDE_LENS_RATIO * r and (m > SLIDE_LENS_ROTATION * lens_median or (
                    m > SLIDE_SHARE_ROTATION * lens_median and share(t, k) > SLIDE_SHARE)):
                mild.append(t)
        return median, lens_median, bool(lens), strict, mild, (len(strict) + len(mild)) / len(rot)

    got = classify(actions, errors)
    if got is None:
        return {"slides_relabelled": 0}
    median, lens_median, has_lens, strict, mild, video_share = got
    if share_from is not None:
        own = classify(*share_from)
        video_share = own[5] if own is not None else video_share
    # The milder tests only where the video slides (see SLIDE_VIDEO_SHARE).
    slid = strict + mild if video_share >= SLIDE_VIDEO_SHARE else strict
    sized = []
    if video_share >= SLIDE_VIDEO_SHARE and calib is not None and SLIDE_SIZE_SURE > 0 and not calib.get("turn_range"):
        done = set(slid)
        for t in turn_flows:
            if actions[t] == Action.MOVE_FORWARD or t in done or confidence[t] >= SLIDE_SIZE_SURE or states[t] is None:
                continue
            k = int(actions[t])
            if not errors[t, 0] < SLIDE_FORWARD_STRONG * errors[t, k]:
                continue
            size, e_size = best_turn_size(scorer, states[t], calib, width, 1.0 if k == 1 else -1.0)
            if size is None or SLIDE_SIZE_BAND[0] <= size / calib["turn_shift"] <= SLIDE_SIZE_BAND[1]:
                continue
            e_fwd = scorer.errors(states[t], [("zoom", z) for z in FORWARD_ZOOMS], refine=False)
            if np.isfinite(e_fwd).any() and np.nanmin(e_fwd) < SLIDE_SIZE_FORWARD * e_size:
                sized.append(t)
    slid = slid + sized
    for t in slid:
        actions[t] = Action.MOVE_FORWARD
        confidence[t] = float(hypothesis_weights(errors[t], tau)[0])
    out = {"turn_rotation_residual": round(median, 4), "slide_share": round(video_share, 4),
           "slides_relabelled": len(slid), "slides_by_size": len(sized)}
    if has_lens:
        out["turn_lens_residual"] = round(lens_median, 4)
    return out


def best_turn_size(scorer, state, calib: dict[str, Any], width: int, sign: float) -> tuple[float | None, float]:
    """The centre shift (fraction of width, > 0) of the turn of one sign, in the video's turn model,
    that lines a pair up best on the warp alone (a grid of one pixel over CALIB_SHIFTS), and its
    residual. (None, nan) where no size leaves a shared view."""
    shifts = np.arange(CALIB_SHIFTS[0], CALIB_SHIFTS[1] + 1e-9, 1.0 / width)
    make = _turn_maker(calib)
    e = scorer.errors(state, [make(sign * x) for x in shifts], refine=False)
    if not np.isfinite(e).any():
        return None, float("nan")
    k = int(np.nanargmin(e))
    return float(shifts[k]), float(e[k])


def lens_rotation_residual(d: np.ndarray, ok: np.ndarray, hyp, width: int, height: int,
                           cache: dict | None = None) -> float:
    """Median distance (pixels) of a pair's image motion ``d`` from the video's own lens rotated
    by the best angle: only the angle is free (a frontal wall slid past moves the view uniformly,
    which the lens cannot do at wide angles). ``cache``: a dict kept across the pairs of a video
    (their turn hypotheses repeat)."""
    cache = {} if cache is None else cache
    if "grid" not in cache:
        cache["grid"] = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
    gx, gy = cache["grid"]
    c0, fr, pitch = hyp[1]

    def motion(c):
        mx, my = hypothesis_map("yaw", (c, fr, pitch), gx, gy, width, height)
        return np.dstack([mx - gx, my - gy])

    if hyp not in cache:
        d0 = motion(c0)
        jac = (motion(c0 * 1.02) - d0) / (0.02 * c0)
        cache[hyp] = d0, jac, _finite2(d0) & _finite2(jac)
    d0, jac, finite = cache[hyp]
    m = ok & _finite2(d) & finite
    if m.sum() < 12:
        return float("nan")
    # One Gauss-Newton step on the centre shift (the angle), about the hypothesis's own.
    step = float((jac[m] * (d[m] - d0[m])).sum() / max(float((jac[m] ** 2).sum()), 1e-9))
    fit = motion(c0 + step)
    r = np.hypot(*(d - fit).transpose(2, 0, 1))[m]
    r = r[np.isfinite(r)]
    return _median(r) if len(r) else float("nan")


def decide(errors: np.ndarray, static: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Pick the best-explaining hypothesis per pair; confidence = its softmax weight.

    The softmax temperature is the video's own median best residual: a difference in residual
    that is large compared with what the best hypothesis leaves is decisive, whatever the
    contrast and texture of this particular video.
    """
    n = len(errors)
    e = np.where(np.isfinite(errors), errors, np.inf)
    best = e.min(axis=1)
    moving = ~static & np.isfinite(best)
    tau = float(np.median(best[moving])) * 0.5 if moving.any() else 1.0
    tau = max(tau, 1e-3)
    actions = np.full(n, int(Action.MOVE_FORWARD), dtype=np.int64)
    confidence = np.ones(n, dtype=np.float32)
    if moving.any():
        p = hypothesis_weights(errors[moving], tau)
        k = p.argmax(axis=1)
        actions[moving] = HYPOTHESIS_ACTIONS[k]
        confidence[moving] = p[np.arange(len(k)), k]
    # Pairs no hypothesis could score (e.g. a blank frame) fall back to forward, the most
    # common action and the safe one for training, with a confidence that says "unknown".
    unknown = ~static & ~np.isfinite(best)
    confidence[unknown] = 1.0 / 3.0
    return actions, np.clip(confidence, 0.0, 1.0), tau


# --- Rotation versus translation (parallax) ------------------------------------------------------


def displacement(kind: str, p, f: np.ndarray, w: int, h: int) -> np.ndarray:
    """The whole image motion (H, W, 2) of a pair from a hypothesis and the flow left after its
    pre-warp: a point x of the first frame lies at map(x + f(x)) in the second."""
    gx, gy = _pixel_grids(h, w)[0]
    mx, my = hypothesis_map(kind, p, gx + f[..., 0], gy + f[..., 1], w, h)
    return np.dstack([mx - gx, my - gy])


@functools.lru_cache(maxsize=8)
def _pixel_grids(h: int, w: int) -> tuple[tuple[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]:
    """Read-only pixel grids of an h x w frame: (x, y) in pixels (float32), and (x, y) centred
    and in widths (as `parallax_fit` uses them)."""
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    x = (x - (w - 1) / 2) / w
    y = (y - (h - 1) / 2) / w
    for a in (gx, gy, x, y):
        a.flags.writeable = False
    return (gx, gy), (x, y)


def parallax_fit(d: np.ndarray, ok: np.ndarray | None = None) -> dict[str, float]:
    """Fit a pair's image motion ``d`` (H, W, 2, pixels) with a pure rotation and a pure translation.

    Rotation (no parallax: the same for every depth): pinhole rotation flow to third order,
    u = a0 + a1 x + a2 x^2 + a3 x^3 + a4 xy + a5 y, v = b0 + b1 y^2 + b2 xy + b3 x + b4 x^2 y
    (x, y: centred, in widths; a forward step's v = s(p) y stays outside it).
    Translation (parallax): every point moves along the line from the focus of expansion e
    (homogeneous, so a sideways slide is e at infinity) by a free, depth-dependent amount; its
    residual is the motion across those lines. Returns the robust (median) residual of each in
    pixels, the rotation's centre shift ``shift`` (pixels, + = content moves right) and the
    median motion ``mag``.
    """
    h, w = d.shape[:2]
    x, y = _pixel_grids(h, w)[1]
    m = np.ones((h, w), bool) if ok is None else ok
    m = m & _finite2(d)
    if m.sum() < 12:
        return {"rot": float("nan"), "trans": float("nan"), "shift": float("nan"), "mag": float("nan")}
    x, y, u, v = x[m], y[m], d[..., 0][m], d[..., 1][m]
    one = np.ones_like(x)
    au = np.stack([one, x, x * x, x * x * x, x * y, y], 1)
    av = np.stack([one, y * y, x * y, x, x * x * y], 1)
    cu = np.linalg.lstsq(au, u, rcond=None)[0]
    cv = np.linalg.lstsq(av, v, rcond=None)[0]
    rot = _median(np.hypot(u - au @ cu, v - av @ cv))
    # (p - e) x d = 0 for e = (ex, ey, ez) homogeneous: ez (x v - y u) - ex v + ey u = 0.
    a = np.stack([x * v - y * u, -v, u], 1)
    e = np.linalg.svd(a, full_matrices=False)[2][-1]
    dx, dy = x * e[0] - e[1], y * e[0] - e[2]
    n = np.hypot(dx, dy) + 1e-9
    trans = _median(np.abs(dx * v - dy * u) / n)
    return {"rot": rot, "trans": trans, "shift": float(cu[0]), "mag": _median(np.hypot(u, v))}
