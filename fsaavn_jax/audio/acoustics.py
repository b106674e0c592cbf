"""Physically based binaural room impulse responses for procedural scenes, as sparse tap tables.

docs/design.md ("The audio-source interface"): dense binaural RIR or spectrogram tables cost N*4*N*... values per scene per
sound, which cannot hold 102 sounds times many scenes. Procedural scenes instead keep, per ordered
(receiver node r, source node s) pair, K *taps* (delay, gain, scene-frame arrival azimuth, whether
the tap came through a wall), plus a few numbers per room for the late reverberant tail. The taps
do not depend on heading: the head model (``head.py``) is applied when rendering, from the azimuth
relative to the heading. Rendering one binaural waveform is a scatter of 4K weights, 5 real FFTs
and 2 inverse FFTs.

Model (every choice below is documented so it can be checked or replaced):

* Geometry. Procedural rooms are rectangles of grid cells (``procedural.FloorPlan.room_grid``);
  walls run along cell boundaries with thickness ``WALL_THICKNESS``, so a room is the shoebox
  between its inner wall faces, floor 0 and ceiling ``ceiling_height``. Source and receiver sit at
  ``EAR_HEIGHT`` = 1.5 m (habitat's agent height; SoundSpaces puts both at the same height).
  Furniture does not block or reflect sound (no scattering), but its surface absorbs: it adds its
  area times its material's alpha_mid to the room's absorption in the tail. Windows are ignored.
* Absorption. Each surface uses its material's *mid-frequency* coefficient, the mean of the 500 Hz
  and 1 kHz octave bands (the usual single-number alpha_mid of room acoustics, e.g. ISO 3382-2's
  T_mid). The pressure reflection factor of a surface is beta = sqrt(1 - alpha).
* Direct path: gain 1/d (d in metres, so 1 at 1 m; d is clamped at ``MIN_DISTANCE``), delay d/c,
  c = 343 m/s. Each wall the straight line crosses at ear height multiplies it by the transmission
  loss ``TRANSMISSION_DB`` (-30 dB, a light partition's mid-frequency sound reduction index), and a
  transmitted tap is rendered through a one-pole low pass (about 1.25 kHz, -6 dB/octave above it,
  the slope of the mass law), so sound from another room is quiet and muffled. No diffraction.
* Early reflections: the image-source method of Allen & Berkley (1979, JASA 65(4)) in the
  receiver's room: images (1 - 2p) x + 2 n L along each axis, with |n - p| reflections off the low
  wall and |n| off the high wall, all images up to total order ``max_order`` (2: 25 images with the
  direct one). Gain prod(beta^hits) / distance.
* Other rooms through openings: a doorway acts as a secondary source (Kirchhoff/Huygens). The
  route is the shortest chain of opening centres through the room adjacency graph (Floyd-Warshall
  over openings); the path length is the sum of its legs, the delay length/c, the gain
  ``DOOR_FACTOR``^(openings passed) / length (-6 dB per opening, the edge-diffraction loss at the
  shadow boundary). The door tap is added only when the straight line is blocked. Its reflections
  use image sources of the last door in the receiver's room and image sources of the source in the
  source's room routed through the first door (images off the wall that holds the door itself are
  dropped: a point on a wall has no image in it).
* Tail (per room): exponentially decaying Gaussian noise, h(t) = A n(t) exp(-3 ln(10) t / T60) for
  t after the pair's onset (the latest kept early tap). T60 by Eyring (1930),
  T60 = 0.161 V / (-S ln(1 - alpha_bar)), alpha_bar the surface-weighted alpha_mid, openings
  counting as alpha = 1 (``opening_absorption``) (Sabine's
  0.161 V / (S alpha_bar) is kept for reference). Its level follows diffuse-field theory: with the
  direct energy 1/r^2, the reverberant energy is 16 pi / R, R = S alpha_bar / (1 - alpha_bar) the
  room constant (Kuttruff, *Room Acoustics*, ch. 5), so sum h^2 = (16 pi / R) exp(-6 ln(10) t0 / T60)
  after the onset t0. The noise is fixed and seeded, independent in each ear (the diffuse field is
  decorrelated between the ears) and not head-filtered. A pair in different rooms hears the
  receiver room's tail scaled by a coupled-room factor: the energy fraction S_o / (A + S_o) that an
  opening of area S_o passes into a room of absorption area A (Kuttruff ch. 5, coupled rooms), per
  opening on the route, or the wall transmission factor when that is larger; 1 in line of sight.
"""

from __future__ import annotations

import dataclasses
import time
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import scipy.signal

from fsaavn_jax.audio import head
from fsaavn_jax.audio.head import SPEED_OF_SOUND
from fsaavn_jax.scenes.materials import BANDS_HZ
from fsaavn_jax.scenes.procedural import BK, WALL_THICKNESS, FloorPlan

EAR_HEIGHT = 1.5
MIN_DISTANCE = 0.25  # m: a source on the receiver's own node is heard as if 25 cm away (gain 4)
TRANSMISSION_DB = -30.0
TRANSMISSION = 10 ** (TRANSMISSION_DB / 20)
DOOR_FACTOR = 0.5  # -6 dB per opening passed
MID_BANDS = (500, 1000)
LN1000 = 3 * np.log(10.0)  # 60 dB of energy decay = amplitude factor 1000
DEFAULT_TAPS = 32
TAIL_SEED = 1234


# ------------------------------------------------------------------------------------- geometry
def room_boxes(plan: FloorPlan) -> tuple[np.ndarray, np.ndarray]:
    """(lo f64[R,3], hi f64[R,3]) of each room's shoebox: inner wall faces, floor, ceiling."""
    g, t = plan.grid_size, WALL_THICKNESS
    lo, hi = [], []
    for r in range(plan.num_rooms):
        i, j = np.nonzero(plan.room_grid == r)
        lo.append(((i.min() - 0.5) * g + t / 2, (j.min() - 0.5) * g + t / 2, 0.0))
        hi.append(((i.max() + 0.5) * g - t / 2, (j.max() + 0.5) * g - t / 2, plan.ceiling_height))
    return np.array(lo, np.float64).reshape(-1, 3), np.array(hi, np.float64).reshape(-1, 3)


def mid_absorption(plan: FloorPlan) -> np.ndarray:
    """f64[M] alpha_mid of every material: mean of the 500 Hz and 1 kHz octave bands."""
    cols = [int(np.flatnonzero(BANDS_HZ == f)[0]) for f in MID_BANDS]
    return plan.absorption[:, cols].astype(np.float64).mean(axis=1)


def room_surface_alpha(plan: FloorPlan) -> np.ndarray:
    """f64[R,6] alpha_mid of the (x-low, x-high, y-low, y-high, floor, ceiling) surfaces of each room."""
    a = mid_absorption(plan)
    w, f, c = a[plan.room_wall_material], a[plan.room_floor_material], a[plan.room_ceiling_material]
    return np.stack([w, w, w, w, f, c], axis=1)


def image_table(max_order: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Allen & Berkley image indices up to total reflection order ``max_order``.

    Returns (p i64[M,3], n i64[M,3], hits i64[M,6]): image m along axis a sits at
    (1 - 2 p) x + 2 n L (coordinates from the low wall, L the room length) after |n - p| reflections
    off the low wall and |n| off the high wall; hits counts them per surface in ``room_surface_alpha``
    order. Row 0 is the direct sound.
    """
    per_axis = [(p, n) for n in range(-max_order, max_order + 1) for p in (0, 1) if abs(n - p) + abs(n) <= max_order]
    rows = []
    for ax in per_axis:
        for ay in per_axis:
            for az in per_axis:
                q = (ax, ay, az)
                hits = [h for (p, n) in q for h in (abs(n - p), abs(n))]
                if sum(hits) <= max_order:
                    rows.append((sum(hits), [p for p, _ in q], [n for _, n in q], hits))
    rows.sort(key=lambda r: r[0])
    return (np.array([r[1] for r in rows]), np.array([r[2] for r in rows]), np.array([r[3] for r in rows]))


def image_positions(src: np.ndarray, lo: np.ndarray, hi: np.ndarray, max_order: int):
    """f64[P,M,3] image sources of points src f[P,3] in shoeboxes lo/hi f[P,3], and hits i64[M,6]."""
    p, n, hits = image_table(max_order)
    x = src[:, None, :] - lo[:, None, :]
    length = (hi - lo)[:, None, :]
    return lo[:, None, :] + (1 - 2 * p) * x + 2 * n * length, hits


def wall_rects(plan: FloorPlan) -> np.ndarray:
    """f64[W,4] (x0, x1, y0, y1) footprints of the wall boxes that stand at ear height."""
    k = (plan.box_kind == BK["wall"]) & (plan.box_lo[:, 2] <= EAR_HEIGHT) & (plan.box_hi[:, 2] >= EAR_HEIGHT)
    lo, hi = plan.box_lo[k].astype(np.float64), plan.box_hi[k].astype(np.float64)
    return np.stack([lo[:, 0], hi[:, 0], lo[:, 1], hi[:, 1]], axis=1)


def wall_crossings(a: np.ndarray, b: np.ndarray, rects: np.ndarray, chunk: int = 8192) -> np.ndarray:
    """i32[P] how many rectangles f[W,4] the segments a -> b (f[P,2]) pass through (slab test)."""
    out = np.zeros(a.shape[0], np.int32)
    if rects.shape[0] == 0:
        return out
    for i in range(0, a.shape[0], chunk):
        p, d = a[i:i + chunk, None, :], (b - a)[i:i + chunk, None, :]
        t0 = np.zeros(p.shape[:2])
        t1 = np.ones(p.shape[:2])
        for ax in range(2):
            lo, hi = rects[None, :, 2 * ax], rects[None, :, 2 * ax + 1]
            dd, pp = d[..., ax], p[..., ax]
            par = np.abs(dd) < 1e-12
            with np.errstate(divide="ignore", invalid="ignore"):
                ta, tb = (lo - pp) / dd, (hi - pp) / dd
            tn, tx = np.minimum(ta, tb), np.maximum(ta, tb)
            inside = (pp >= lo) & (pp <= hi)
            tn = np.where(par, np.where(inside, -np.inf, np.inf), tn)
            tx = np.where(par, np.where(inside, np.inf, -np.inf), tx)
            t0, t1 = np.maximum(t0, tn), np.minimum(t1, tx)
        out[i:i + chunk] = (t0 < t1).sum(axis=1)
    return out


def opening_routes(plan: FloorPlan):
    """Shortest routes between openings through rooms (Floyd-Warshall over opening centres).

    Returns centres f64[D,3] (at ear height), dist f64[D,D] route length between openings (0 on the
    diagonal, inf when unconnected), hops i64[D,D] openings passed after the first, and
    wall f64[R,D] the surface index (``room_surface_alpha`` order) of room r holding opening d, -1 if
    the opening does not touch the room.
    """
    ops, rooms = plan.openings.astype(np.float64), plan.opening_rooms
    d = ops.shape[0]
    mid = (ops[:, 2] + ops[:, 3]) / 2
    cx = np.where(ops[:, 0] == 0, ops[:, 1], mid)
    cy = np.where(ops[:, 0] == 0, mid, ops[:, 1])
    centres = np.stack([cx, cy, np.full(d, EAR_HEIGHT)], axis=1)
    share = (rooms[:, None, :, None] == rooms[None, :, None, :]).any(axis=(2, 3))
    dist = np.where(share, np.linalg.norm(centres[:, None] - centres[None], axis=-1), np.inf)
    np.fill_diagonal(dist, 0.0)
    hops = np.where(share, 1, 0)
    np.fill_diagonal(hops, 0)
    for k in range(d):
        via = dist[:, k, None] + dist[None, k, :]
        better = via < dist - 1e-9
        dist = np.where(better, via, dist)
        hops = np.where(better, hops[:, k, None] + hops[None, k, :], hops)
    lo, hi = room_boxes(plan)
    wall = -np.ones((plan.num_rooms, d), np.int64)
    for j in range(d):
        ax = int(ops[j, 0])
        for r in rooms[j]:
            side = int(abs(ops[j, 1] - hi[r, ax]) < abs(ops[j, 1] - lo[r, ax]))
            wall[r, j] = 2 * ax + side
    return centres, dist, hops, wall


# ------------------------------------------------------------------------------------ the tables
@dataclasses.dataclass(frozen=True, eq=False)
class Acoustics:
    """Sparse binaural acoustics of one scene. N nodes, K taps, R rooms, T samples (1 s).

    Attributes:
      sample_rate: Hz.
      delays: f32[N,N,K] seconds from emission at source s (axis 1) to arrival at receiver r (axis 0).
      gains: f32[N,N,K] pressure amplitude (1/m); 0 for unused taps.
      azimuths: f32[N,N,K] arrival direction at the receiver, scene frame (radians, CCW from +x):
        the direction the sound comes *from*.
      transmitted: bool[N,N,K] the tap went through a wall (rendered muffled).
      tail_onset: f32[N,N] seconds at which the receiver room's tail starts for the pair.
      tail_gain: f32[N,N] coupling factor of the tail (1 in the same room).
      node_room: i32[N] room of each node.
      room_rt60: f32[R] Eyring T60 (s) at mid frequency; room_rt60_sabine: f32[R] Sabine's value.
      room_tail_amp: f32[R] A, the tail's noise amplitude per sample at t = 0.
      tail_noise: f32[2,T] the fixed unit-variance noise of the (left, right) tail.
      tail_shift: i32[N,N,2] where the pair's (left, right) tail starts reading ``tail_noise``
        (circularly): every receiver hears its own realisation of the diffuse field.
      build_seconds: time ``scene_acoustics`` took.
    """

    sample_rate: int
    delays: np.ndarray
    gains: np.ndarray
    azimuths: np.ndarray
    transmitted: np.ndarray
    tail_onset: np.ndarray
    tail_gain: np.ndarray
    node_room: np.ndarray
    room_rt60: np.ndarray
    room_rt60_sabine: np.ndarray
    room_tail_amp: np.ndarray
    tail_noise: np.ndarray
    tail_shift: np.ndarray
    build_seconds: float = 0.0

    @property
    def nbytes(self) -> int:
        return sum(getattr(self, f.name).nbytes for f in dataclasses.fields(self) if isinstance(getattr(self, f.name), np.ndarray))

    def pair(self, r: int, s: int) -> dict:
        """Everything ``render_binaural_np`` needs for receiver r and source s (numpy)."""
        room = self.node_room[r]
        return dict(delays=self.delays[r, s], gains=self.gains[r, s], azimuths=self.azimuths[r, s],
                    transmitted=self.transmitted[r, s], rt60=self.room_rt60[room],
                    tail_amp=self.room_tail_amp[room] * self.tail_gain[r, s], tail_onset=self.tail_onset[r, s],
                    noise=shifted_noise(np, self.tail_noise, self.tail_shift[r, s]))

    def jax_tables(self) -> dict:
        """The tables as jnp arrays, for ``render_pair`` (put them in the env state or a SceneBank)."""
        keys = ("delays", "gains", "azimuths", "transmitted", "tail_onset", "tail_gain", "node_room",
                "room_rt60", "room_tail_amp", "tail_noise", "tail_shift")
        return {k: jnp.asarray(getattr(self, k)) for k in keys}


def furniture_absorption(plan: FloorPlan) -> tuple[np.ndarray, np.ndarray]:
    """(area f64[R], absorption area f64[R]) of the furniture in each room at mid frequency.

    Every furniture/decor box counts with its surface minus the face resting on the floor (boxes
    that touch each other are not merged: an overestimate of a few per cent of the area).
    """
    a = mid_absorption(plan)
    k = plan.box_piece >= 0
    lo, hi = plan.box_lo[k].astype(np.float64), plan.box_hi[k].astype(np.float64)
    e = hi - lo
    area = 2 * (e[:, 0] * e[:, 1] + e[:, 0] * e[:, 2] + e[:, 1] * e[:, 2]) - e[:, 0] * e[:, 1] * (lo[:, 2] <= 1e-6)
    room = plan.room_at((lo[:, :2] + hi[:, :2]) / 2)
    ok = room >= 0
    R = plan.num_rooms
    return (np.bincount(room[ok], area[ok], R), np.bincount(room[ok], (area * a[plan.box_material[k]])[ok], R))


def opening_absorption(plan: FloorPlan) -> np.ndarray:
    """f64[R] absorption area (m^2) that each room's doorways and archways add.

    Sound energy that reaches an opening leaves the room: an opening absorbs like a surface with
    alpha = 1 (the classical "open window" of Sabine's theory). Its area was counted as wall, so it
    adds area * (1 - alpha_wall). This neglects the energy the neighbouring room sends back
    (Kuttruff ch. 5, coupled rooms), which is small when that room is itself absorbing. Without
    it, corridors and open-plan rooms with several openings rang for 2 s (p90 of the Replica-like
    rooms' T60 was 2.0 s).
    """
    ops = plan.openings.astype(np.float64)
    area = (ops[:, 3] - ops[:, 2]) * np.minimum(ops[:, 4], plan.ceiling_height)
    wall = mid_absorption(plan)[plan.room_wall_material]
    out = np.zeros(plan.num_rooms)
    for side in range(2):
        rooms = plan.opening_rooms[:, side]
        ok = rooms >= 0
        np.add.at(out, rooms[ok], area[ok] * (1 - wall[rooms[ok]]))
    return out


def room_absorption_area(plan: FloorPlan) -> np.ndarray:
    """f64[R] equivalent absorption area (m^2, Sabine) of each room: surfaces, openings and furniture."""
    lo, hi = room_boxes(plan)
    e = hi - lo
    areas = np.stack([e[:, 1] * e[:, 2]] * 2 + [e[:, 0] * e[:, 2]] * 2 + [e[:, 0] * e[:, 1]] * 2, axis=1)
    return (areas * room_surface_alpha(plan)).sum(axis=1) + opening_absorption(plan) + furniture_absorption(plan)[1]


def room_tails(plan: FloorPlan, sample_rate: int):
    """Per room (Eyring T60 f64[R], Sabine T60 f64[R], tail amplitude A f64[R]) at mid frequency."""
    lo, hi = room_boxes(plan)
    ext = hi - lo
    vol = ext.prod(axis=1)
    areas = np.stack([ext[:, 1] * ext[:, 2]] * 2 + [ext[:, 0] * ext[:, 2]] * 2 + [ext[:, 0] * ext[:, 1]] * 2, axis=1)
    absorb = (areas * room_surface_alpha(plan)).sum(axis=1) + opening_absorption(plan)
    f_area, f_absorb = furniture_absorption(plan)
    surf = areas.sum(axis=1) + f_area
    abar = (absorb + f_absorb) / surf
    k = 24 * np.log(10.0) / SPEED_OF_SOUND  # 0.161 s/m
    eyring = k * vol / (-surf * np.log1p(-abar))
    sabine = k * vol / (surf * abar)
    e_rev = 16 * np.pi * (1 - abar) / (surf * abar)  # reverberant energy / direct energy at 1 m
    amp = np.sqrt(2 * LN1000 * e_rev / (sample_rate * eyring))  # sum_n (A e^{-LN1000 n/(fs T)})^2 = e_rev
    return eyring, sabine, amp


def tail_noise(num_samples: int, seed: int = TAIL_SEED, block_seconds: float = 0.01) -> np.ndarray:
    """f32[2,T] fixed decorrelated Gaussian noise for the (left, right) tail, with unit power in
    every 10 ms block of each ear: a diffuse field brings both ears the same energy, so the
    two ears' short-time energy envelopes are made equal while their waveforms stay independent.
    """
    noise = np.random.default_rng(seed).standard_normal((2, num_samples))
    block = max(1, int(round(block_seconds * num_samples)))  # T samples = 1 s
    edges = np.arange(0, num_samples, block)
    sizes = np.diff(np.append(edges, num_samples))
    power = np.add.reduceat(noise ** 2, edges, axis=1) / sizes
    return (noise / np.sqrt(np.repeat(power, sizes, axis=1))).astype(np.float32)


def shifted_noise(xp, noise, shift):
    """f[2,T] ``noise`` f[2,T] read circularly from ``shift`` i[2] on (ear e gets noise[e, shift[e]:] then
    its start).

    Why: with one noise realisation shared by every pair, a tonal sound meets the same chance
    spectral peaks of the tail in one ear at every receiver, which biased the ILD of all
    tail-dominated receivers the same way (+1.4 dB median over the western half of Replica-like
    scene 0, where the direct sound says -3 dB). Independent realisations per pair and ear, as
    in a real diffuse field, remove the bias; the shifts are a fixed seeded table, so rendering
    stays deterministic.
    """
    T = noise.shape[-1]
    idx = (xp.arange(T)[None, :] + shift[:, None]) % T
    return xp.take_along_axis(noise, idx, axis=1)


def _taps_from(points, rcv, extra_len, extra_gain, refl):
    """delay, gain, azimuth f64[P,M] of sound leaving points f[P,M,3] towards receivers f[P,3]."""
    v = points - rcv[:, None, :]
    dist = np.maximum(np.linalg.norm(v, axis=-1), MIN_DISTANCE)
    length = extra_len[:, None] + dist
    return length / SPEED_OF_SOUND, refl * extra_gain[:, None] / length, np.arctan2(v[..., 1], v[..., 0])


def pair_taps(plan: FloorPlan, rcv_xy: np.ndarray, src_xy: np.ndarray, max_order: int = 2, routes=None):
    """Candidate taps for receiver/source pairs (all of them, before the K strongest are kept).

    Args:
      rcv_xy, src_xy: f[P,2] positions in metres (at ear height).

    Returns dict of f64[P,C] delay, gain, azimuth, bool[P,C] transmitted, with C = 2 M (M images),
    i32[P] walls crossed, openings passed (0 for same room or line of sight).
    """
    lo, hi = room_boxes(plan)
    beta = np.sqrt(1 - room_surface_alpha(plan))
    centres, odist, ohops, owall = routes if routes is not None else opening_routes(plan)
    P = rcv_xy.shape[0]
    z = np.full((P, 1), EAR_HEIGHT)
    rcv = np.concatenate([rcv_xy, z], axis=1).astype(np.float64)
    src = np.concatenate([src_xy, z], axis=1).astype(np.float64)
    rr, rs = plan.room_at(rcv_xy), plan.room_at(src_xy)
    same = rr == rs
    walls = wall_crossings(rcv[:, :2], src[:, :2], wall_rects(plan))
    zero = np.zeros(P)

    # (a)+(b) same room: images of the source in the receiver's room.
    img, hits = image_positions(src, lo[rr], hi[rr], max_order)
    M = hits.shape[0]
    refl = np.prod(beta[rr][:, None, :] ** hits[None], axis=-1)
    d_s, g_s, a_s = _taps_from(img, rcv, zero, np.ones(P), refl)

    # Different rooms: the straight line (transmitted through walls) ...
    d_dir, g_dir, a_dir = (x[:, 0] for x in _taps_from(src[:, None], rcv, zero, np.ones(P), np.ones((P, 1))))
    g_dir = g_dir * TRANSMISSION ** walls
    # ... and the route through openings: last door d (receiver side), first door e (source side).
    D = centres.shape[0]
    n_hops = np.zeros(P, np.int64)
    if D:
        inc_r = owall[rr] >= 0  # [P,D]
        inc_s = owall[rs] >= 0
        leg_r = np.where(inc_r, np.linalg.norm(centres[None, :, :2] - rcv[:, None, :2], axis=-1), np.inf)
        leg_s = np.where(inc_s, np.linalg.norm(centres[None, :, :2] - src[:, None, :2], axis=-1), np.inf)
        tot = leg_r[:, :, None] + odist[None] + leg_s[:, None, :]  # [P,D,D]
        flat = np.argmin(tot.reshape(P, -1), axis=1)
        dd, ee = flat // D, flat % D
        routed = np.isfinite(tot.reshape(P, -1)[np.arange(P), flat]) & ~same
        dd, ee = np.where(routed, dd, 0), np.where(routed, ee, 0)
        n_hops = np.where(routed, 1 + ohops[dd, ee], 0)
        fac = np.where(routed, DOOR_FACTOR ** n_hops, 0.0)
        mid = odist[dd, ee]
        mid = np.where(np.isfinite(mid), mid, 0.0)
        src_leg = np.linalg.norm(centres[ee] - src, axis=-1)
        # Images of the last door in the receiver's room (image 0 is the door itself).
        dimg, _ = image_positions(centres[dd], lo[rr], hi[rr], max_order)
        mask = np.broadcast_to(hits[None], (P, M, 6))
        w_r = owall[rr, dd]
        drop_r = np.take_along_axis(mask, np.broadcast_to(w_r[:, None, None], (P, M, 1)), axis=2)[..., 0] > 0
        refl_r = np.prod(beta[rr][:, None, :] ** hits[None], axis=-1) * ~drop_r
        d_r, g_r, a_r = _taps_from(dimg, rcv, src_leg + mid, fac, refl_r)
        blocked = walls > 0
        g_r[:, 0] *= blocked  # the door tap only where the straight line is blocked
        # Images of the source in its own room, routed through the first door to the receiver.
        simg, _ = image_positions(src, lo[rs], hi[rs], max_order)
        w_s = owall[rs, ee]
        drop_s = np.take_along_axis(mask, np.broadcast_to(w_s[:, None, None], (P, M, 1)), axis=2)[..., 0] > 0
        refl_s = np.prod(beta[rs][:, None, :] ** hits[None], axis=-1) * ~drop_s
        img_leg = np.linalg.norm(simg - centres[ee][:, None, :], axis=-1)  # [P,M]
        rcv_leg = np.maximum(np.linalg.norm(centres[dd] - rcv, axis=-1), MIN_DISTANCE)
        length = img_leg + (mid + rcv_leg)[:, None]
        v = centres[dd] - rcv
        d_i = length[:, 1:] / SPEED_OF_SOUND
        g_i = (refl_s * fac[:, None] / length)[:, 1:]
        a_i = np.broadcast_to(np.arctan2(v[:, 1], v[:, 0])[:, None], (P, M - 1))
        diff = ~same[:, None]
        other_d = np.concatenate([d_dir[:, None], d_r, d_i], axis=1)  # [P, 2M]
        other_g = np.concatenate([g_dir[:, None], g_r, g_i], axis=1)
        other_a = np.concatenate([a_dir[:, None], a_r, a_i], axis=1)
    else:
        other_d = np.concatenate([d_dir[:, None], np.zeros((P, 2 * M - 1))], axis=1)
        other_g = np.concatenate([g_dir[:, None], np.zeros((P, 2 * M - 1))], axis=1)
        other_a = np.concatenate([a_dir[:, None], np.zeros((P, 2 * M - 1))], axis=1)
        diff = ~same[:, None]
    pad = np.zeros((P, M))
    same_d, same_g, same_a = (np.concatenate([x, pad], axis=1) for x in (d_s, g_s, a_s))
    transmitted = np.zeros((P, 2 * M), bool)
    transmitted[:, 0] = ~same & (walls > 0)
    return dict(
        delay=np.where(diff, other_d, same_d), gain=np.where(diff, other_g, same_g),
        azimuth=np.where(diff, other_a, same_a), transmitted=transmitted,
        walls=np.where(same, 0, walls).astype(np.int32), openings=n_hops.astype(np.int32),
        door=np.where(n_hops > 0, dd, -1).astype(np.int32) if D else np.full(P, -1, np.int32),
    )


def keep_strongest(taps: dict, k: int):
    """(delay, gain, azimuth f32[P,K], transmitted bool[P,K]): the k largest gains, by delay, zeros last."""
    g = taps["gain"]
    k_eff = min(k, g.shape[1])
    idx = np.argpartition(-g, k_eff - 1, axis=1)[:, :k_eff]
    key = np.where(np.take_along_axis(g, idx, 1) > 0, np.take_along_axis(taps["delay"], idx, 1), np.inf)
    order = np.argsort(key, axis=1, kind="stable")  # by arrival, unused taps last
    idx = np.take_along_axis(idx, order, 1)
    out = [np.take_along_axis(taps[n], idx, 1) for n in ("delay", "gain", "azimuth", "transmitted")]
    out[0] = np.where(out[1] > 0, out[0], 0.0)
    if k_eff < k:
        out = [np.pad(x, ((0, 0), (0, k - k_eff))) for x in out]
    return (out[0].astype(np.float32), out[1].astype(np.float32), out[2].astype(np.float32), out[3].astype(bool))


def scene_acoustics(plan: FloorPlan, scene, sample_rate: int | None = None, max_taps: int = DEFAULT_TAPS,
                    max_order: int = 2, seed: int = TAIL_SEED, num_samples: int | None = None,
                    positions: np.ndarray | None = None) -> Acoustics:
    """Precompute the sparse acoustics of a procedural scene.

    Args:
      plan: the scene's FloorPlan (``sets.load_procedural(...)`` gives it with the Scene).
      scene: the Scene (its ``positions`` f32[N,2] are used; ``sample_rate`` defaults to its own);
        may be None when ``positions`` and ``sample_rate`` are given.
      max_taps: K taps kept per pair (the strongest).
      max_order: image-source reflection order.
      seed: seed of the tail noise.
      num_samples: T of the tail noise (default 1 s).
    """
    t0 = time.perf_counter()
    pos = np.asarray(scene.positions if positions is None else positions, np.float64)
    sr = int(sample_rate if sample_rate is not None else scene.sample_rate)
    n = pos.shape[0]
    routes = opening_routes(plan)
    absorb = room_absorption_area(plan)
    ops = plan.openings.astype(np.float64)
    open_area = np.append((ops[:, 3] - ops[:, 2]) * np.minimum(ops[:, 4], plan.ceiling_height), 0.0)
    rcv = np.repeat(pos, n, axis=0)
    src = np.tile(pos, (n, 1))
    d, g, a, t = [], [], [], []
    onset = np.zeros(n * n, np.float32)
    coupling = np.zeros(n * n, np.float32)
    chunk = 4096
    for i in range(0, n * n, chunk):
        taps = pair_taps(plan, rcv[i:i + chunk], src[i:i + chunk], max_order, routes)
        kept = keep_strongest(taps, max_taps)
        for lst, x in zip((d, g, a, t), kept):
            lst.append(x)
        onset[i:i + chunk] = kept[0].max(axis=1)
        w, o, door = taps["walls"], taps["openings"], taps["door"]
        room_r = plan.room_at(rcv[i:i + chunk])
        door_c = np.where(door >= 0, np.sqrt(open_area[door] / (absorb[room_r] + open_area[door])), 0.0) ** o
        coupling[i:i + chunk] = np.where(w == 0, 1.0, np.maximum(np.where(o > 0, door_c, 0.0), TRANSMISSION ** w))
    rt60, sabine, amp = room_tails(plan, sr)
    node_room = plan.room_at(pos).astype(np.int32)
    K = max_taps
    return Acoustics(
        sample_rate=sr,
        delays=np.concatenate(d).reshape(n, n, K), gains=np.concatenate(g).reshape(n, n, K),
        azimuths=np.concatenate(a).reshape(n, n, K), transmitted=np.concatenate(t).reshape(n, n, K),
        tail_onset=onset.reshape(n, n), tail_gain=coupling.reshape(n, n), node_room=node_room,
        room_rt60=rt60.astype(np.float32), room_rt60_sabine=sabine.astype(np.float32),
        room_tail_amp=amp.astype(np.float32), tail_noise=tail_noise(num_samples or sr, seed),
        tail_shift=np.random.default_rng(seed + 1).integers(0, num_samples or sr, (n, n, 2)).astype(np.int32),
        build_seconds=time.perf_counter() - t0,
    )


# -------------------------------------------------------------------------------------- rendering
# FFT sizes 2^a * m: XLA's CPU FFT is fastest on these smooth lengths; for 1 s at 44.1 kHz the
# smallest is 92160 = 2^11 * 45, faster than both the next power of two and 2T itself
# (docs/benchmarks.md, "audio/acoustics.py: smooth FFT lengths").
_FFT_FACTORS = (1, 3, 5, 9, 15, 45)


def fft_length(num_samples: int) -> int:
    """Smallest length 2^a * m (m in 1, 3, 5, 9, 15, 45) >= 2T - 1: linear convolution of a T-sample
    clip with a T-sample IR without wrap-around. 44100 -> 92160, 16000 -> 32768."""
    need = 2 * int(num_samples) - 1
    return min(m << max(0, int(np.ceil(np.log2(need / m)))) for m in _FFT_FACTORS)


def _ear_weights(xp, delays, gains, azimuths, transmitted, heading, sample_rate):
    """Fractional sample positions f[2,K] and the (direct, low-passed) weights f[2,K] at each ear."""
    rel = azimuths - heading * (np.pi / 2)
    pos = (delays[None, :] + xp.moveaxis(head.ear_delays(rel, xp), -1, 0)) * sample_rate
    alpha = xp.moveaxis(head.ear_alphas(rel, xp), -1, 0)
    tr = transmitted[None, :]
    w_direct = xp.where(tr, 0.0, gains[None, :] * alpha)
    w_low = xp.where(tr, gains[None, :], gains[None, :] * (1 - alpha))
    return xp.maximum(pos, 0.0), w_direct, w_low


def _tail(xp, noise, rt60, tail_amp, tail_onset, sample_rate):
    """f[2,T] the diffuse tail: A n(t) exp(-ln(1000) t / T60) after the onset."""
    t = xp.arange(noise.shape[-1]) / sample_rate
    env = tail_amp * xp.exp(-LN1000 / rt60 * t) * (t >= tail_onset)
    return noise * env


def impulse_responses_np(delays, gains, azimuths, transmitted, heading, rt60, tail_amp, tail_onset, noise,
                         sample_rate, num_samples):
    """(h_direct f64[2,T], h_low f64[2,T]): y = h_direct * x + h_low * LP(x) at each ear."""
    pos, wd, wl = _ear_weights(np, np.asarray(delays, np.float64), np.asarray(gains, np.float64),
                               np.asarray(azimuths, np.float64), np.asarray(transmitted, bool), float(heading),
                               sample_rate)
    T = num_samples
    hd, hl = np.zeros((2, T + 1)), np.zeros((2, T + 1))
    i0 = np.floor(pos).astype(np.int64)
    f = pos - i0
    ear = np.broadcast_to(np.arange(2)[:, None], pos.shape)
    for off, w in ((0, 1 - f), (1, f)):
        idx = np.minimum(i0 + off, T)  # taps past the end land in a dropped sample
        np.add.at(hd, (ear, idx), wd * w)
        np.add.at(hl, (ear, idx), wl * w)
    hd = hd[:, :T] + _tail(np, np.asarray(noise[:, :T], np.float64), rt60, tail_amp, tail_onset, sample_rate)
    return hd, hl[:, :T]


def render_binaural_np(delays, gains, azimuths, transmitted, heading, clip, rt60, tail_amp, tail_onset, noise,
                       sample_rate):
    """Reference renderer (numpy/scipy): f32[2,T] binaural waveform for a mono clip f[T].

    Args:
      delays, gains, azimuths: f[K] taps of one (receiver, source) pair; transmitted: bool[K].
      heading: receiver heading h in {0,1,2,3} (any real is accepted).
      clip: f[T] mono source signal.
      rt60, tail_amp, tail_onset: the pair's tail (``Acoustics.pair``); noise f[2,>=T].
    Returns the first T samples of the linear convolution, as SoundSpaces truncates.
    """
    x = np.asarray(clip, np.float64)
    T = x.shape[0]
    hd, hl = impulse_responses_np(delays, gains, azimuths, transmitted, heading, rt60, tail_amp, tail_onset,
                                  noise, sample_rate, T)
    b, a = head.head_shadow_lowpass(sample_rate)
    x_low = scipy.signal.lfilter(b, a, x)
    y = [scipy.signal.fftconvolve(x, hd[e])[:T] + scipy.signal.fftconvolve(x_low, hl[e])[:T] for e in range(2)]
    return np.stack(y).astype(np.float32)


def binaural_transfer(delays, gains, azimuths, transmitted, heading, rt60, tail_amp, tail_onset, noise,
                      sample_rate: int, fft_len: int):
    """c64[2, fft_len//2+1]: the spectrum H of the binaural RIR of one pair at one heading (JAX).

    The rendered waveform is ``irfft(rfft(clip) * H)[:, :T]``. Shapes as in ``render_binaural``.
    """
    T = noise.shape[-1]
    # Per-pair scalars behind a barrier, so XLA does not recompute them per sample of the broadcasts
    # below (docs/environment.md, the fusion pitfall).
    heading, rt60, tail_amp, tail_onset = jax.lax.optimization_barrier(
        (jnp.asarray(heading, jnp.float32), jnp.asarray(rt60, jnp.float32), jnp.asarray(tail_amp, jnp.float32),
         jnp.asarray(tail_onset, jnp.float32)))
    pos, wd, wl = _ear_weights(jnp, delays.astype(jnp.float32), gains.astype(jnp.float32),
                               azimuths.astype(jnp.float32), transmitted, heading, sample_rate)
    i0 = jnp.floor(pos)
    f = (pos - i0)[..., None]
    i0 = i0.astype(jnp.int32)
    # Each tap is a fractional delay (linear interpolation between samples i0 and i0 + 1) of
    # ``wd`` x + ``wl`` LP(x). LP's impulse response g is short (``head.lowpass_kernel``), so the tap's
    # whole response is written in place: weight at i0 + j = wd ((1-f) [j=0] + f [j=1])
    # + wl ((1-f) g[j] + f g[j-1]). One scatter per ear and one rfft then give H, instead of an
    # rfft of a direct and a low-passed channel each (a third fewer FFTs per observation).
    g = head.lowpass_kernel(sample_rate)
    g0 = jnp.asarray(np.append(g, 0.0), jnp.float32)  # g[j], j = 0..M
    g1 = jnp.asarray(np.append(0.0, g), jnp.float32)  # g[j - 1]
    unit = jnp.zeros(g0.shape, jnp.float32).at[0].set(1.0)
    step = jnp.zeros(g0.shape, jnp.float32).at[1].set(1.0)
    w = (wd[..., None] * ((1 - f) * unit + f * step) + wl[..., None] * ((1 - f) * g0 + f * g1))  # [2,K,M+1]
    idx = jnp.minimum(i0[..., None] + jnp.arange(g0.shape[0]), T)  # taps past the end land in a dropped sample
    ear = jnp.broadcast_to(jnp.arange(2)[:, None, None], idx.shape)
    h = jnp.zeros((2, T + 1), jnp.float32).at[ear, idx].add(w)[:, :T]
    h = h + _tail(jnp, noise, rt60, tail_amp, tail_onset, sample_rate)
    return jnp.fft.rfft(h, n=fft_len)


@partial(jax.jit, static_argnames=("sample_rate",))
def render_binaural(delays, gains, azimuths, transmitted, heading, clip, rt60, tail_amp, tail_onset, noise,
                    sample_rate: int):
    """JAX renderer, same arguments and result as ``render_binaural_np``; jit-able and vmappable.

    Shapes: delays/gains/azimuths f32[K], transmitted bool[K], heading i32[] or f32[], clip f32[T],
    rt60/tail_amp/tail_onset f32[], noise f32[2,>=T]. Returns f32[2,T]. Cost: a scatter of
    2 * K * 129 weights, 3 rfft and 2 irfft of ``fft_length(T)`` points (``tap_bank.TapBank``
    precomputes the clip's rfft and saves one).
    """
    T = clip.shape[-1]
    L = fft_length(T)
    H = binaural_transfer(delays, gains, azimuths, transmitted, heading, rt60, tail_amp, tail_onset,
                          noise[:, :T], sample_rate, L)
    xf = jnp.fft.rfft(clip.astype(jnp.float32), n=L)
    return jnp.fft.irfft(xf * H, n=L)[:, :T]


def render_pair(tables: dict, r, s, heading, clip, sample_rate: int):
    """f32[2,T] binaural waveform at receiver node r (heading h) of source node s playing clip f32[T].

    ``tables`` is ``Acoustics.jax_tables()``; r, s, heading are i32[] (vmap over them for a batch).
    """
    room = tables["node_room"][r]
    return render_binaural(
        tables["delays"][r, s], tables["gains"][r, s], tables["azimuths"][r, s], tables["transmitted"][r, s],
        heading, clip, tables["room_rt60"][room], tables["room_tail_amp"][room] * tables["tail_gain"][r, s],
        tables["tail_onset"][r, s], shifted_noise(jnp, tables["tail_noise"], tables["tail_shift"][r, s]),
        sample_rate=sample_rate)


def schroeder_rt60(h: np.ndarray, sample_rate: int, lo_db: float = -5.0, hi_db: float = -35.0) -> float:
    """T60 (s) of an impulse response f[T] by Schroeder backward integration, fitted on [-5, -35] dB (T30)."""
    e = np.cumsum((np.asarray(h, np.float64) ** 2)[::-1])[::-1]
    edc = 10 * np.log10(e / e[0] + 1e-300)
    sel = (edc <= lo_db) & (edc >= hi_db)
    t = np.arange(len(h))[sel] / sample_rate
    slope = np.polyfit(t, edc[sel], 1)[0]
    return -60.0 / slope
