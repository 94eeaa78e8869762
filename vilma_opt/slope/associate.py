"""Data association under the current trajectory: ceiling levels, registration and face pairs.

Run once per outer iteration (the solve then keeps them fixed):

* :func:`ceiling_levels`: horizontal levels (a ceiling, beam soffits, a lowered bay) as the
  peaks of the ceiling observations' world heights; each observation joins the nearest level
  within the gate, the rest are left out.
* :func:`registration_pairs`: point-to-plane pairs between the sweeps of turns k and k + lag.
  Normals come from the target sweep (PCA of 10 neighbours, planar neighbourhoods only); a
  source return pairs with its nearest target return within the gate if their normals agree.
* :func:`vertical_pairs`: within one sweep, pairs of returns on the same planar near-vertical
  face (normals agree, both on the plane) that differ in height by ``vertical_min_height_m``;
  the residual is their separation along the face's horizontal normal.

Everything is seeded (subsets by sweep index), so a run is reproducible.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ..config import SlopeConfig
from .kinematics import SlopeHeadingModel
from .observe import Sweep
from .problem import Pairs

_NEIGHBOURS = 10
_PLANARITY = 0.005  # a planar neighbourhood: smallest / middle eigenvalue of its scatter
_MAX_RADIUS_M = 0.6  # neighbourhoods wider than this are not local planes


def ceiling_levels(
    heights: np.ndarray, cfg: SlopeConfig, *, gate_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """(levels, level of each observation or -1) from observed ceiling heights (m)."""
    h = heights[np.isfinite(heights)]
    if h.size < 10:
        return np.zeros(0), np.full(heights.size, -1, np.int64)
    lo, hi = np.floor(h.min() * 100) / 100, np.ceil(h.max() * 100) / 100 + 0.01
    edges = np.arange(lo, hi + 0.01, 0.01)
    counts, _ = np.histogram(h, edges)
    smooth = np.convolve(np.pad(counts, 2), np.ones(5), mode="valid").astype(float)  # 5 cm window
    centres = 0.5 * (edges[1:] + edges[:-1])
    levels = []
    need = cfg.level_min_share * h.size
    taken = np.zeros(h.size, bool)
    for _ in range(8):
        avail = smooth.copy()
        if avail.max() < need:
            break
        c = centres[int(np.argmax(avail))]
        near = ~taken & (np.abs(h - c) < gate_m)
        if near.sum() < need:
            break
        level = float(np.median(h[near]))
        levels.append(level)
        taken |= np.abs(h - level) < 2 * gate_m
        smooth[np.abs(centres - level) < 2 * gate_m] = 0
    levels = np.sort(np.array(levels))
    assign = np.full(heights.size, -1, np.int64)
    if levels.size:
        d = np.abs(heights[:, None] - levels[None, :])
        best = np.argmin(d, axis=1)
        ok = d[np.arange(heights.size), best] < gate_m
        assign[ok] = best[ok]
    return levels, assign


def _normals(xyz: np.ndarray, tree: cKDTree) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals and a planar flag (N,) from the 10 nearest neighbours."""
    k = min(_NEIGHBOURS, len(xyz))
    d, idx = tree.query(xyz, k=k)
    nb = xyz[idx]  # (N, k, 3)
    c = nb - nb.mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", c, c) / k
    w, v = np.linalg.eigh(cov)
    normal = v[:, :, 0]
    # Residuals of pairs on neighbourhoods with lambda_0 / lambda_1 above 0.005 (edges, corners,
    # curved panels) scatter 2-7x more than on clean planes: their normals are biased.
    planar = (w[:, 0] < _PLANARITY * w[:, 1]) & (d[:, -1] < _MAX_RADIUS_M)
    return normal, planar


def _side_arrays(sw: Sweep, idx: np.ndarray, model: SlopeHeadingModel):
    return sw.x_m[idx].astype(float), model.sensor_offset_m + sw.z_m[idx].astype(float), sw.t_s[idx]


class SweepGeometry:
    """Every sweep in the world under one trajectory: points, k-d tree, normals (computed once
    per outer iteration and shared by the registration and the vertical faces)."""

    def __init__(self, sweeps: list[Sweep], model: SlopeHeadingModel):
        self.by_index = {sw.index: sw for sw in sweeps}
        self.world = {sw.index: model.points(sw.x_m, sw.z_m, sw.t_s) for sw in sweeps}
        self.trees = {k: cKDTree(v) for k, v in self.world.items() if len(v) >= _NEIGHBOURS}
        self.normals = {k: _normals(self.world[k], self.trees[k]) for k in self.trees}
        # unit ray of every return (sensor to point): the incidence gate
        self.rays = {}
        for sw in sweeps:
            origin = model.points(np.zeros(len(sw)), np.zeros(len(sw)), sw.t_s)
            ray = self.world[sw.index] - origin
            self.rays[sw.index] = ray / np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-9)

    def facing(self, k: int, idx: np.ndarray, normal: np.ndarray, cos_max: float) -> np.ndarray:
        """Returns ``idx`` of sweep k seen within the incidence limit of ``normal``: grazing
        returns carry the beam footprint's spread along the range (centimetres at 80 deg)."""
        return np.abs(np.einsum("ij,ij->i", self.rays[k][idx], normal)) >= cos_max


def registration_pairs(
    sweeps: list[Sweep],
    model: SlopeHeadingModel,
    cfg: SlopeConfig,
    gate_m: float,
    *,
    geometry: SweepGeometry | None = None,
) -> Pairs:
    """Point-to-plane pairs between sweeps k and k + lag (see the module docstring)."""
    geo = geometry or SweepGeometry(sweeps, model)
    by_index = {k: v for k, v in geo.by_index.items() if k in geo.trees}
    world, trees, normals = geo.world, geo.trees, geo.normals
    cols = {k: [] for k in ("xa", "wa", "ta", "xb", "wb", "tb", "n", "ka", "kb")}
    for a in sorted(by_index):
        for lag in cfg.registration_lags:
            b = a + lag
            if b not in by_index:
                continue
            pb = world[b]
            d, j = trees[a].query(pb, distance_upper_bound=gate_m)
            ok = np.isfinite(d)
            i_src = np.flatnonzero(ok)
            j_tgt = j[ok]
            n_t, planar_t = normals[a]
            n_s, planar_s = normals[b]
            cos_max = np.cos(np.radians(cfg.max_incidence_deg))
            good = (
                planar_t[j_tgt]
                & planar_s[i_src]
                & (np.abs(np.einsum("ij,ij->i", n_t[j_tgt], n_s[i_src])) > 0.9)
            )
            good &= geo.facing(a, j_tgt, n_t[j_tgt], cos_max) & geo.facing(
                b, i_src, n_t[j_tgt], cos_max
            )
            i_src, j_tgt = i_src[good], j_tgt[good]
            if i_src.size > cfg.registration_max_pairs:
                rng = np.random.default_rng([a, lag])
                pick = np.sort(rng.choice(i_src.size, cfg.registration_max_pairs, replace=False))
                i_src, j_tgt = i_src[pick], j_tgt[pick]
            xb, wb, tb = _side_arrays(by_index[b], i_src, model)
            xa, wa, ta = _side_arrays(by_index[a], j_tgt, model)
            for key, val in (
                ("xa", xb),
                ("wa", wb),
                ("ta", tb),
                ("xb", xa),
                ("wb", wa),
                ("tb", ta),
                ("n", n_t[j_tgt]),
                ("ka", np.full(i_src.size, b)),
                ("kb", np.full(i_src.size, a)),
            ):
                cols[key].append(val)
    return _pairs("registration", cols, cfg.registration_sigma_m)


def vertical_pairs(
    sweeps: list[Sweep],
    model: SlopeHeadingModel,
    cfg: SlopeConfig,
    *,
    geometry: SweepGeometry | None = None,
) -> Pairs:
    """Pairs of returns on one planar near-vertical face, at different heights."""
    geo = geometry or SweepGeometry(sweeps, model)
    sin_tilt = np.sin(np.radians(cfg.vertical_max_tilt_deg))
    cols = {k: [] for k in ("xa", "wa", "ta", "xb", "wb", "tb", "n", "ka", "kb", "h0")}
    for sw in sweeps:
        if sw.index not in geo.trees or len(sw) < 50:
            continue
        xyz, tree = geo.world[sw.index], geo.trees[sw.index]
        n, planar = geo.normals[sw.index]
        cand = np.flatnonzero(planar & (np.abs(n[:, 2]) < sin_tilt))
        cand = cand[geo.facing(sw.index, cand, n[cand], np.cos(np.radians(cfg.max_incidence_deg)))]
        if cand.size < 2:
            continue
        if cand.size > 4 * cfg.vertical_max_pairs:  # enough candidates to find the pairs kept
            rng = np.random.default_rng([sw.index, 3])
            cand = np.sort(rng.choice(cand, 4 * cfg.vertical_max_pairs, replace=False))
        k = min(32, len(xyz))
        _, nb = tree.query(xyz[cand], k=k)
        ni = n[cand][:, None, :]
        agree = planar[nb] & (
            np.abs(np.einsum("nkj,nkj->nk", n[nb], np.broadcast_to(ni, n[nb].shape))) > 0.97
        )
        th_sw = model.theta.interpolate(sw.t_s)
        near_turn = np.abs(th_sw[nb] - th_sw[cand][:, None]) <= cfg.vertical_max_dtheta_rad
        agree &= near_turn
        rel = xyz[nb] - xyz[cand][:, None, :]
        on_plane = np.abs(np.einsum("nkj,nkj->nk", rel, np.broadcast_to(ni, rel.shape))) < 0.02
        dz = np.where(agree & on_plane, np.abs(rel[:, :, 2]), 0.0)
        best = np.argmax(dz, axis=1)
        lever = dz[np.arange(cand.size), best]
        ok = lever >= cfg.vertical_min_height_m
        i_a, i_b = cand[ok], nb[ok, best[ok]]
        fine = geo.facing(sw.index, i_b, n[i_a], np.cos(np.radians(cfg.max_incidence_deg)))
        i_a, i_b = i_a[fine], i_b[fine]
        if i_a.size == 0:
            continue
        if i_a.size > cfg.vertical_max_pairs:
            rng = np.random.default_rng([sw.index, 7])
            pick = np.sort(rng.choice(i_a.size, cfg.vertical_max_pairs, replace=False))
            i_a, i_b = i_a[pick], i_b[pick]
        nh = n[i_a].copy()
        nh[:, 2] = 0.0
        nh /= np.linalg.norm(nh, axis=1, keepdims=True)
        xa, wa, ta = _side_arrays(sw, i_a, model)
        xb, wb, tb = _side_arrays(sw, i_b, model)
        heading = model.states.at(model.r0_m * model.theta.interpolate(ta))[:, 2]
        for key, val in (
            ("xa", xa),
            ("wa", wa),
            ("ta", ta),
            ("xb", xb),
            ("wb", wb),
            ("tb", tb),
            ("n", nh),
            ("ka", np.full(i_a.size, sw.index)),
            ("kb", np.full(i_a.size, sw.index)),
            ("h0", heading),
        ):
            cols[key].append(val)
    return _pairs("verticals", cols, cfg.vertical_sigma_m, heading=True)


def _pairs(source: str, cols: dict, sigma: float, *, heading: bool = False) -> Pairs:
    def cat(key, shape=(0,)):
        return np.concatenate(cols[key]) if cols[key] else np.zeros(shape)

    return Pairs(
        source=source,
        x_a=cat("xa"),
        w_a=cat("wa"),
        t_a=cat("ta"),
        x_b=cat("xb"),
        w_b=cat("wb"),
        t_b=cat("tb"),
        normal=cat("n", (0, 3)),
        sigma_m=sigma,
        extra={"sweep_a": cat("ka").astype(np.int64), "sweep_b": cat("kb").astype(np.int64)},
        heading0_rad=cat("h0") if heading else None,
    )
