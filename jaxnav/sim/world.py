"""The deterministic part of a simulation: trajectory, landmarks, observations, schedule.

A :class:`World` is built once per configuration (and world seed); every Monte Carlo run
of it shares the trajectory, the landmark field and the keyframe schedule, and differs
only in IMU noise, biases, initial error and pixel noise (:mod:`jaxnav.sim.runs`).  That
keeps the schedule unbatched, so the filter's ``lax.cond`` predicates stay scalar under
``vmap`` (ARCHITECTURE.md "Shapes are static, events are masks").

Truth is "option (A)" of MATH.md §3.3: the pose is an analytic function of time, its
derivatives come from ``jax.jacfwd``, and the IMU samples ``ω^b``, ``f^b`` are taken at the
middle of each IMU interval (they hold over ``[t_j, t_{j+1})``).  An error-free INS then
drifts only by the integration error of the discrete mechanization (measured in the tests).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from jaxnav import rotations
from jaxnav.camera import PinholeCamera, downward_camera_R_cb
from jaxnav.program_cache import persistent_jit
from jaxnav.rotations import euler_zyx_to_dcm, vee
from jaxnav.sim.presets import SimConfig

# Periods of the roll, pitch and altitude excitation, s (incommensurate with the loop).
_ROLL_PERIOD = 13.0
_PITCH_PERIOD = 17.0
_ALT_PERIOD = 37.0


def _pose(cfg: SimConfig, t: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Position ``(3,)`` and ``C_b^n`` ``(3, 3)`` at time ``t`` (scalar, s), body FLU."""
    w = 2.0 * math.pi / cfg.loop_period
    th = w * t
    p = jnp.stack(
        [
            cfg.loop_a * jnp.cos(th),
            cfg.loop_b * jnp.sin(th),
            cfg.altitude + cfg.altitude_wiggle * jnp.sin(2.0 * math.pi * t / _ALT_PERIOD),
        ]
    )
    yaw = jnp.arctan2(cfg.loop_b * jnp.cos(th), -cfg.loop_a * jnp.sin(th))
    amp = math.radians(cfg.attitude_wiggle_deg)
    roll = amp * jnp.sin(2.0 * math.pi * t / _ROLL_PERIOD)
    pitch = amp * jnp.sin(2.0 * math.pi * t / _PITCH_PERIOD + 1.0)
    return p, euler_zyx_to_dcm(roll, pitch, yaw)


def trajectory_kinematics(
    cfg: SimConfig, t: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Exact kinematics at times ``t`` ``(N,)``: ``p, v, C_b^n, ω^b_ib, f^b``.

    ``v = ṗ`` and ``a = p̈`` by forward-mode autodiff; ``[ω]_× = Cᵀ Ċ``;
    ``f^b = Cᵀ (a − g^n)`` with ``g^n = (0, 0, −g)`` (MATH.md §3.2, §3.3 option A).
    """
    out = _KINEMATICS(jnp.asarray(t, dtype=jnp.float64), cfg=cfg)
    return tuple(np.asarray(x) for x in out)  # type: ignore[return-value]


def _kinematics_program(t: jax.Array, cfg: SimConfig) -> tuple[jax.Array, ...]:
    """:func:`trajectory_kinematics` as one traced program over ``t (N,)``."""
    g_n = jnp.array([0.0, 0.0, -cfg.gravity])

    def one(tt: jax.Array) -> tuple[jax.Array, ...]:
        pos = lambda s: _pose(cfg, s)[0]  # noqa: E731
        rot = lambda s: _pose(cfg, s)[1]  # noqa: E731
        p, C = _pose(cfg, tt)
        v = jax.jacfwd(pos)(tt)
        a = jax.jacfwd(jax.jacfwd(pos))(tt)
        Cdot = jax.jacfwd(rot)(tt)
        omega = vee(C.T @ Cdot)
        f = C.T @ (a - g_n)
        return p, v, C, omega, f

    return jax.vmap(one)(t)


_KINEMATICS = persistent_jit(_kinematics_program, static_argnames=("cfg",), name="jaxnav.sim.trajectory_kinematics")


class Schedule(NamedTuple):
    """Static-shape keyframe schedule (MATH.md §10); ``K`` keyframes, ``M`` feature slots.

    Attributes:
        kf_frame: ``(K,)`` camera-frame index of each keyframe.
        kf_imu: ``(K,)`` IMU sample index of each keyframe.
        kf_t: ``(K,)`` keyframe times, s.
        kf_pass: ``(K,)`` loop pass (0 = first pass).
        seq_valid: ``(K,)`` a sequential triplet ``(k-2, k-1, k)`` ends at keyframe k.
        seq_idx: ``(K, 2)`` keyframe indices ``(i1, i2)`` of that triplet.
        seq_slots: ``(K, M, 3)`` slot indices of each matched feature in the three keyframes.
        seq_mask: ``(K, M)`` valid matched features.
        loop_valid, loop_idx, loop_slots, loop_mask: the same for loop triplets (first two
            keyframes from the first pass, the third from a later pass).
    """

    kf_frame: np.ndarray
    kf_imu: np.ndarray
    kf_t: np.ndarray
    kf_pass: np.ndarray
    seq_valid: np.ndarray
    seq_idx: np.ndarray
    seq_slots: np.ndarray
    seq_mask: np.ndarray
    loop_valid: np.ndarray
    loop_idx: np.ndarray
    loop_slots: np.ndarray
    loop_mask: np.ndarray


@dataclass
class World:
    """A simulated world: truth at the IMU rate, landmarks, camera, observations, schedule.

    Attributes:
        cfg: the configuration it was built from.
        t: ``(N,)`` IMU sample times, s (from 0).
        p, v, C: true position ``(N, 3)`` m, velocity ``(N, 3)`` m/s, ``C_b^n`` ``(N, 3, 3)``.
        omega, f: error-free IMU samples ``(N, 3)`` (rad/s, m/s²), each holding over its
            interval; the last one is never integrated.
        landmarks: ``(L, 3)`` points in n, m.
        camera, R_cb, lever_arm: intrinsics, ``C_c^b`` and ``ℓ^b`` (m).
        frame_imu: ``(F,)`` IMU index of each camera frame.
        obs_ids: ``(F, M)`` landmark id per slot (−1: empty).
        obs_uv: ``(F, M, 2)`` noise-free pixels (0 in empty slots, never NaN).
        obs_mask: ``(F, M)`` slot holds an observation.
        schedule: keyframes and triplets.
    """

    cfg: SimConfig
    t: np.ndarray
    p: np.ndarray
    v: np.ndarray
    C: np.ndarray
    omega: np.ndarray
    f: np.ndarray
    landmarks: np.ndarray
    camera: PinholeCamera
    R_cb: np.ndarray
    lever_arm: np.ndarray
    frame_imu: np.ndarray
    obs_ids: np.ndarray
    obs_uv: np.ndarray
    obs_mask: np.ndarray
    schedule: Schedule

    @property
    def num_steps(self) -> int:
        return int(self.t.shape[0])


def _landmark_field(cfg: SimConfig, rng: np.random.Generator, track_xy: np.ndarray) -> np.ndarray:
    """Uniform points within ``landmark_band`` of the ground track, heights in ``±relief``."""
    lo = track_xy.min(axis=0) - cfg.landmark_band
    hi = track_xy.max(axis=0) + cfg.landmark_band
    area_box = float(np.prod(hi - lo))
    n_box = rng.poisson(cfg.landmark_density * area_box)
    pts = rng.uniform(lo, hi, size=(n_box, 2))
    # the ground track, thinned to a spacing of a quarter band width (one loop suffices)
    seg = np.linalg.norm(np.diff(track_xy, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    step = cfg.landmark_band / 4.0
    _, first = np.unique(np.floor(arc / step), return_index=True)
    track = track_xy[first]
    keep = np.zeros(n_box, dtype=bool)
    for s in range(0, n_box, 20000):
        d2 = ((pts[s : s + 20000, None, :] - track[None]) ** 2).sum(-1).min(axis=1)
        keep[s : s + 20000] = d2 <= cfg.landmark_band**2
    pts = pts[keep]
    z = rng.uniform(-cfg.relief, cfg.relief, size=(len(pts), 1))
    return np.concatenate([pts, z], axis=1)


def _observe(
    cfg: SimConfig,
    camera: PinholeCamera,
    R_cb: np.ndarray,
    lever: np.ndarray,
    p: np.ndarray,
    C: np.ndarray,
    landmarks: np.ndarray,
    priority: np.ndarray,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Visible landmarks of each frame, at most ``max_features`` kept by a fixed priority.

    A fixed per-landmark priority (not a per-frame random choice) means the same landmarks
    stay selected while visible, as a feature tracker would keep them.
    """
    M = cfg.max_features
    F = len(p)
    ids = np.full((F, M), -1, dtype=np.int32)
    uv = np.zeros((F, M, 2))
    mask = np.zeros((F, M), dtype=bool)
    R = C @ R_cb  # (F, 3, 3) camera-to-n
    c = p + np.einsum("fij,j->fi", C, lever)
    # footprint radius on the ground, used to cull candidates cheaply
    half_diag = 0.5 * math.hypot(camera.width, camera.height) / camera.fx
    reach = (cfg.altitude + cfg.altitude_wiggle + cfg.relief) * half_diag * 1.5 + cfg.relief
    for k in range(F):
        d2 = ((landmarks[:, :2] - c[k, :2]) ** 2).sum(-1)
        cand = np.nonzero(d2 < reach**2)[0]
        Xc = (landmarks[cand] - c[k]) @ R[k]  # rows: R^T (X - c)
        depth = Xc[:, 2]
        ok = depth > 1e-3
        cand, Xc, depth = cand[ok], Xc[ok], depth[ok]
        u = camera.fx * Xc[:, 0] / depth + camera.cx
        v = camera.fy * Xc[:, 1] / depth + camera.cy
        inside = (u >= 0) & (u < camera.width) & (v >= 0) & (v < camera.height)
        cand, u, v = cand[inside], u[inside], v[inside]
        order = np.argsort(-priority[cand], kind="stable")[:M]
        n = len(order)
        ids[k, :n] = cand[order]
        uv[k, :n, 0] = u[order]
        uv[k, :n, 1] = v[order]
        mask[k, :n] = True
    return ids, uv, mask


def match_slots(ids_a: np.ndarray, ids_b: np.ndarray, ids_c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each slot of frame c, the slots in a and b with the same landmark id."""
    M = len(ids_c)
    slots = np.zeros((M, 3), dtype=np.int32)
    mask = np.zeros(M, dtype=bool)
    pos_a = {int(i): s for s, i in enumerate(ids_a) if i >= 0}
    pos_b = {int(i): s for s, i in enumerate(ids_b) if i >= 0}
    n = 0
    for s, i in enumerate(ids_c):
        i = int(i)
        if i >= 0 and i in pos_a and i in pos_b:
            slots[n] = (pos_a[i], pos_b[i], s)
            mask[n] = True
            n += 1
    return slots, mask


def _schedule(cfg: SimConfig, frame_imu: np.ndarray, t: np.ndarray, ids: np.ndarray,
              num_landmarks: int, p: np.ndarray) -> Schedule:  # fmt: skip
    kf_frame = np.arange(0, len(frame_imu), cfg.keyframe_every, dtype=np.int32)
    kf_imu = frame_imu[kf_frame].astype(np.int32)
    kf_t = t[kf_imu]
    kf_pass = np.floor(kf_t / cfg.loop_period + 1e-9).astype(np.int32)
    K, M = len(kf_frame), cfg.max_features
    kf_ids = ids[kf_frame]
    V = np.zeros((K, num_landmarks + 1), dtype=np.float32)
    rows = np.repeat(np.arange(K), M)
    V[rows, kf_ids.reshape(-1)] = 1.0  # id −1 lands in the last (dummy) column
    V = V[:, :num_landmarks]

    seq_valid = np.zeros(K, dtype=bool)
    seq_idx = np.zeros((K, 2), dtype=np.int32)
    seq_slots = np.zeros((K, M, 3), dtype=np.int32)
    seq_mask = np.zeros((K, M), dtype=bool)
    for k in range(2, K):
        s, m = match_slots(kf_ids[k - 2], kf_ids[k - 1], kf_ids[k])
        seq_idx[k] = (k - 2, k - 1)
        if m.sum() >= cfg.min_triplets:
            seq_valid[k], seq_slots[k], seq_mask[k] = True, s, m

    loop_valid = np.zeros(K, dtype=bool)
    loop_idx = np.zeros((K, 2), dtype=np.int32)
    loop_slots = np.zeros((K, M, 3), dtype=np.int32)
    loop_mask = np.zeros((K, M), dtype=bool)
    first = np.nonzero(kf_pass == 0)[0]
    if len(first) >= 2:
        pair_vis = V[first[:-1]] * V[first[1:]]  # (P, L)
        counts = pair_vis @ V.T  # (P, K)
        last_loop = -math.inf
        for k in (int(x) for x in np.nonzero(kf_pass >= 1)[0]):
            if kf_t[k] - last_loop < cfg.loop_interval - 1e-9:
                continue
            # a loop pair must be at least half a loop older than the current keyframe
            old_enough = kf_t[first[1:]] <= kf_t[k] - 0.5 * cfg.loop_period
            c_k = np.where(old_enough, counts[:, k], -1.0)
            best = float(c_k.max())
            if best < cfg.min_triplets:
                continue
            # among the pairs that see at least half as many common landmarks as the best one,
            # take the one farthest from the current position: a loop triplet whose third view
            # nearly coincides with the first two is close to degenerate, and the loop-time
            # position error (metres) would then exceed the baseline it has to resolve
            ok = c_k >= max(cfg.min_triplets, 0.5 * best)
            pk = p[kf_imu[k]]
            dist = np.minimum(np.linalg.norm(p[kf_imu[first[:-1]]] - pk, axis=1),
                              np.linalg.norm(p[kf_imu[first[1:]]] - pk, axis=1))  # fmt: skip
            j = int(np.argmax(np.where(ok, dist, -1.0)))
            i1, i2 = int(first[j]), int(first[j + 1])
            s, m = match_slots(kf_ids[i1], kf_ids[i2], kf_ids[k])
            if m.sum() < cfg.min_triplets:
                continue
            loop_valid[k], loop_idx[k], loop_slots[k], loop_mask[k] = True, (i1, i2), s, m
            last_loop = kf_t[k]
    return Schedule(kf_frame, kf_imu, kf_t, kf_pass, seq_valid, seq_idx, seq_slots, seq_mask,
                    loop_valid, loop_idx, loop_slots, loop_mask)  # fmt: skip


def build_world(cfg: SimConfig) -> World:
    """Build the deterministic world of a configuration (seeded by ``cfg.world_seed``).

    Raises ``ValueError`` when the IMU rate is not a whole multiple of the camera rate (the
    frames must fall on IMU samples) or the duration is too short for one keyframe triplet.
    """
    ratio = cfg.imu_rate_hz / cfg.camera_rate_hz
    if abs(ratio - round(ratio)) > 1e-9 or ratio < 1:
        raise ValueError(
            f"imu_rate_hz ({cfg.imu_rate_hz}) must be a whole multiple of camera_rate_hz ({cfg.camera_rate_hz})"
        )
    steps_per_frame = int(round(ratio))
    dt = 1.0 / cfg.imu_rate_hz
    n = int(round(cfg.duration * cfg.imu_rate_hz)) + 1
    if n < 2 * cfg.keyframe_every * steps_per_frame + 1:
        raise ValueError(f"duration {cfg.duration} s is too short for a keyframe triplet")
    t = np.arange(n) * dt
    p, v, C, _, _ = trajectory_kinematics(cfg, t)
    _, _, _, omega, f = trajectory_kinematics(cfg, t + 0.5 * dt)

    rng = np.random.default_rng(cfg.world_seed)
    landmarks = _landmark_field(cfg, rng, p[:, :2])
    priority = rng.random(len(landmarks))
    camera = PinholeCamera(
        fx=cfg.focal_px, fy=cfg.focal_px, cx=cfg.image_width / 2.0, cy=cfg.image_height / 2.0,
        width=cfg.image_width, height=cfg.image_height,
    )  # fmt: skip
    R_cb = downward_camera_R_cb()
    lever = np.asarray(cfg.lever_arm, dtype=np.float64)
    frame_imu = np.arange(0, n, steps_per_frame, dtype=np.int32)
    ids, uv, mask = _observe(cfg, camera, R_cb, lever, p[frame_imu], C[frame_imu], landmarks,
                             priority)  # fmt: skip
    schedule = _schedule(cfg, frame_imu, t, ids, len(landmarks), np.asarray(p))
    return World(cfg, t, p, v, C, omega, f, landmarks, camera, R_cb, lever, frame_imu,
                 ids, uv, mask, schedule)  # fmt: skip


def truth_by_discrete_mechanization(world: World) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Option (B) truth (MATH.md §3.3): integrate the error-free samples with the discrete
    mechanization, written independently of :mod:`jaxnav.ins` (NumPy, quaternions).

    Returns ``(p, v, C_b^n)`` at every IMU sample, starting from the analytic state at t=0.
    """
    n = world.num_steps
    g = np.array([0.0, 0.0, -world.cfg.gravity])
    p = np.zeros((n, 3))
    v = np.zeros((n, 3))
    q = np.zeros((n, 4))
    p[0], v[0] = world.p[0], world.v[0]
    q[0] = rotations.dcm_to_quat_wxyz(world.C[0])
    Cs = np.zeros((n, 3, 3))
    Cs[0] = rotations.quat_wxyz_to_dcm(q[0])
    for j in range(n - 1):
        dt = world.t[j + 1] - world.t[j]
        rv = world.omega[j] * dt
        ang = np.linalg.norm(rv)
        dq = np.concatenate([[math.cos(ang / 2)], np.sinc(ang / 2 / math.pi) * rv / 2])
        qn = rotations.quat_wxyz_multiply(q[j], dq)
        q[j + 1] = qn / np.linalg.norm(qn)
        Cs[j + 1] = rotations.quat_wxyz_to_dcm(q[j + 1])
        v[j + 1] = v[j] + (0.5 * (Cs[j] + Cs[j + 1]) @ world.f[j] + g) * dt
        p[j + 1] = p[j] + 0.5 * (v[j] + v[j + 1]) * dt
    return p, v, Cs
