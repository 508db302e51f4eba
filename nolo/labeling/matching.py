"""Keypoint matching instead of dense flow: the paper's NOLO(M) ablation.

OpenCV ORB (default) or SIFT keypoints are matched between the two frames (Lowe's ratio
test, then RANSAC on a similarity transform to drop outliers). The matched displacements
feed the same hypotheses, calibration and decision as dense flow (nolo.labeling.rule): a
hypothesis's residual is the robust mean distance between where it predicts each matched
point and where the point was found, relative to the frame width.
"""

from __future__ import annotations

from typing import Any

import cv2
import numpy as np

from nolo.labeling.rule import hypothesis_map

MATCHERS = ("orb", "sift")
MIN_MATCHES = 6  # fewer matches than this carry no usable evidence
RESIDUAL_CAP = 0.1  # fraction of width: one wrong match cannot outweigh many right ones


class MatchScorer:
    name = "matching"

    def __init__(self, detector: str = "orb", features: int = 500, ratio: float = 0.8, ransac: bool = True):
        if detector not in MATCHERS:
            raise ValueError(f"unknown keypoint detector {detector!r}; choose from {', '.join(MATCHERS)}")
        self.detector_name, self.ratio, self.ransac, self.features = detector, float(ratio), bool(ransac), int(features)
        if detector == "orb":
            # A small edge threshold finds keypoints on small frames too.
            self.detector = cv2.ORB_create(nfeatures=features, edgeThreshold=8, patchSize=15, fastThreshold=10)
            self.matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
        else:
            self.detector = cv2.SIFT_create(nfeatures=features)
            self.matcher = cv2.BFMatcher(cv2.NORM_L2)
        self._cache: dict[int, Any] = {}

    def describe(self) -> dict[str, Any]:
        return {"backend": "matching", "detector": self.detector_name, "features": self.features,
                "ratio": self.ratio, "ransac": self.ransac}

    def _detect(self, img: np.ndarray):
        key = id(img)
        hit = self._cache.get(key)
        if hit is not None and hit[0] is img:
            return hit[1], hit[2]
        kp, des = self.detector.detectAndCompute(img, None)
        pts = np.float32([k.pt for k in kp]) if kp else np.zeros((0, 2), np.float32)
        if len(self._cache) > 4:  # consecutive pairs share a frame: keep only the last few
            self._cache.clear()
        self._cache[key] = (img, pts, des)
        return pts, des

    def matches(self, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Matched point positions (M, 2) in a and in b."""
        pa, da = self._detect(a)
        pb, db = self._detect(b)
        if da is None or db is None or len(pa) < 2 or len(pb) < 2:
            return np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32)
        pairs = self.matcher.knnMatch(da, db, k=2)
        good = [m[0] for m in pairs if len(m) == 2 and m[0].distance < self.ratio * m[1].distance]
        if not good:
            return np.zeros((0, 2), np.float32), np.zeros((0, 2), np.float32)
        xa = pa[[m.queryIdx for m in good]]
        xb = pb[[m.trainIdx for m in good]]
        if self.ransac and len(good) >= MIN_MATCHES:
            # A similarity transform covers both a shift (turn) and a zoom (forward step).
            _, inl = cv2.estimateAffinePartial2D(xa, xb, method=cv2.RANSAC, ransacReprojThreshold=0.03 * a.shape[1])
            if inl is not None and inl.sum() >= MIN_MATCHES:
                keep = inl.ravel().astype(bool)
                xa, xb = xa[keep], xb[keep]
        return xa, xb

    def prepare(self, a: np.ndarray, b: np.ndarray):
        xa, xb = self.matches(a, b)
        return xa, xb, a.shape

    def errors(self, state, hyps: list[tuple[str, float]], refine: bool = True) -> np.ndarray:
        xa, xb, (h, w) = state
        out = np.full(len(hyps), np.nan)
        if len(xa) < MIN_MATCHES:
            return out
        for i, (kind, p) in enumerate(hyps):
            if kind == "shift":
                # Unlike dense flow there is no residual flow to absorb a slightly-off calibrated
                # shift (or the larger motion at the image edges): let the shift move by a quarter.
                dx = float(np.median(xb[:, 0] - xa[:, 0])) / w
                s = float(np.clip(dx, p - 0.25 * abs(p), p + 0.25 * abs(p))) if refine else p
                pred = xa + np.float32([s * w, 0.0])
            else:
                px, py = hypothesis_map(kind, p, xa[:, 0], xa[:, 1], w, h)
                pred = np.stack([px, py], axis=1)
            inside = np.isfinite(pred).all(axis=1) & (pred[:, 0] >= 0) & (pred[:, 0] <= w - 1)
            if inside.sum() < MIN_MATCHES:
                continue
            d = np.linalg.norm(pred[inside] - xb[inside], axis=1) / w
            out[i] = float(np.minimum(d, RESIDUAL_CAP).mean())
        return out
