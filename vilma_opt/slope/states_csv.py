"""The slow states of a slope-heading solve as ``slope_states.csv``: one row per knot, the
distance rolled, the five states and their sigmas; read back with the theta they belong to."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..config import DeviceConfig
from ..errors import InputFileError
from ..model import ThetaSeries
from .kinematics import STATE_NAMES, SlopeHeadingModel, SlowStates, check_mount


def write_states_csv(path, states: SlowStates) -> None:
    """The slow states at the knots: ``s,pitch,roll,heading,lateral,elevation`` and their sigmas
    (metres along the distance rolled, radians, metres), one row per knot (a
    :class:`~vilma_opt.slope.SlopeHeadingResult` writes its own ``states`` so)."""
    st = states
    sig = st.sigma if st.sigma is not None else np.full_like(st.values, np.nan)
    names = ",".join([*STATE_NAMES, *(f"sigma_{n}" for n in STATE_NAMES)])
    np.savetxt(
        Path(path),
        np.column_stack([st.knots_m, st.values, sig]),
        fmt="%.9g",
        delimiter=",",
        header="s," + names,
        comments="",
    )


def read_states_csv(path, theta: ThetaSeries, device: DeviceConfig) -> SlopeHeadingModel:
    """The model written by ``vilma-opt refine --model slope-heading``: its ``slope_states.csv``
    (:func:`write_states_csv`) and its theta (``theta.csv``, the floor-relative theta the states
    belong to). Raises :class:`InputFileError` naming the file for a missing column, a knot grid
    that is not uniform, non-finite values or a theta the states do not cover; a
    :class:`~vilma_opt.errors.ConfigError` for a device whose scan plane is turned off the axle
    (:func:`~vilma_opt.slope.kinematics.check_mount`)."""
    check_mount(device)
    path = Path(path)
    try:
        with path.open(encoding="utf-8") as f:
            header = f.readline().strip().split(",")
            rows = np.loadtxt(f, delimiter=",", ndmin=2)
    except (OSError, ValueError, UnicodeDecodeError) as e:
        raise InputFileError(path, f"not a slope_states.csv ({e})") from None
    need = ["s", *STATE_NAMES]
    missing = [c for c in need if c not in header]
    if missing:
        raise InputFileError(
            path, f"missing column(s) {', '.join(missing)}; expected s,{','.join(STATE_NAMES)},..."
        )
    if rows.shape[1] != len(header):
        raise InputFileError(
            path, f"rows have {rows.shape[1]} values but the header names {len(header)} columns"
        )
    if rows.shape[0] < 3:
        raise InputFileError(path, f"only {rows.shape[0]} knot(s); the states need at least 3")
    col = {c: rows[:, header.index(c)] for c in header}
    values = np.column_stack([col[c] for c in STATE_NAMES])
    knots = col["s"]
    if not np.all(np.isfinite(values)) or not np.all(np.isfinite(knots)):
        raise InputFileError(path, "non-finite knot or state values")
    step = float(np.median(np.diff(knots)))
    if step <= 0 or np.max(np.abs(np.diff(knots) - step)) > 1e-6 * max(1.0, step):
        raise InputFileError(path, "the knots (column s) are not a uniform, increasing grid")
    sig_cols = [f"sigma_{c}" for c in STATE_NAMES]
    sigma = np.column_stack([col[c] for c in sig_cols]) if all(c in col for c in sig_cols) else None
    s_theta = device.rolling_radius_m * theta.theta_rad
    if s_theta.min() < knots[0] - step or s_theta.max() > knots[-1] + step:
        raise InputFileError(
            path,
            f"the states cover s = {knots[0]:.2f} .. {knots[-1]:.2f} m but theta rolls "
            f"{s_theta.min():.2f} .. {s_theta.max():.2f} m: not the states of this theta",
        )
    states = SlowStates(float(knots[0]), step, values, float(s_theta[0]), sigma)
    return SlopeHeadingModel.of(theta, states, device)
