"""MuJoCo C's box-box collider (``mjc_BoxBox``, engine_collision_box.c, as shipped in 3.3.0)
re-implemented in JAX for MJX, for Meta-World (``MetaWorld(box_box="c")``, its default).

Why: MJX 3.3.0's box-box is another algorithm (SAT + face clipping) and differs from C in
exactly what the Meta-World grasp depends on (C reports a face contact's dist as half the
penetration, puts the point midway between the surfaces, and picks other points). This port
follows C step by step, including the driver's removal of box-box contacts at identical
positions and C's contact frame; a backend puts it in MJX's collision table for its own
calls only (:func:`c_box_box_colliders`, ``mjx_fixes.fixed_mjx``). Measurements and the known residual: docs/envs_metaworld.md,
"peg-insert in MJX".
"""
from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from dcsl_jax.envs.mjx_fixes import c_frame, pinned_mjx

__all__ = ["c_box_box_colliders", "box_box_collider"]

_MINVAL = 1e-15  # mujoco.mjMINVAL
_BOX_NCON = 4
# C's "rotmore": the signed permutation that turns face `f` (axis f % 3, side f // 3) into +z.
_FACE_ROT = np.array([
    [[0, 0, -1], [0, 1, 0], [1, 0, 0]],
    [[1, 0, 0], [0, 0, -1], [0, 1, 0]],
    [[1, 0, 0], [0, 1, 0], [0, 0, 1]],
    [[0, 0, 1], [0, 1, 0], [-1, 0, 0]],
    [[1, 0, 0], [0, 0, 1], [0, -1, 0]],
    [[-1, 0, 0], [0, 1, 0], [0, 0, -1]],
], dtype=np.float64)
_OTHER_AXES = np.array([[1, 2], [0, 2], [1, 0]])  # C's (ax1, ax2) / (pax1, pax2) per axis


def _clip_rect(orig, dirs, valid, half):
    """Intersections of segments ``orig + t dirs`` (t in [0, 1]) with the lines x = +-half[0]
    and y = +-half[1], kept where the other coordinate is within the rectangle; C's loop order
    (segment, then coordinate q, then side j). Returns t, q, l, c2, ok: [nseg * 4]."""
    out = []
    for i in range(orig.shape[0]):
        for q in (0, 1):
            a, b = orig[i, q], dirs[i, q]
            c, d = orig[i, 1 - q], dirs[i, 1 - q]
            b_ok = jnp.abs(b) > _MINVAL
            b_safe = jnp.where(b_ok, b, 1.0)
            for j in (-1.0, 1.0):
                l = half[q] * j
                t = (l - a) / b_safe
                c2 = c + d * t
                ok = valid[i] & b_ok & (t >= 0) & (t <= 1) & (jnp.abs(c2) <= half[1 - q])
                out.append((t, q, l, c2, ok, i))
    return out


def _box_box_c(p1, m1, s1, p2, m2, s2, margin):
    """Candidate contacts of two boxes as MuJoCo C's mjc_BoxBox computes them.

    Returns (dist [24], pos [24, 3], normal [3], ok [24]): C's contacts are the ``ok``
    candidates in order. Faithful to C's quirks: a face contact's ``dist`` is *half* the
    penetration of the incident point and its position the midpoint between the incident
    point and the reference face; edge contacts report the full depth.
    """
    dt = p1.dtype
    pos21 = m1.T @ (p2 - p1)
    pos12 = m2.T @ (p1 - p2)
    rot = m1.T @ m2
    rott = rot.T
    rotabs = jnp.abs(rot)
    plen2 = rotabs @ s2
    plen1 = rotabs.T @ s1
    # ---- separating axes: the 6 face normals (C order c1_0, c2_0, c1_1, ...)
    c1 = -jnp.abs(pos21) + s1 + plen2
    c2 = -jnp.abs(pos12) + s2 + plen1
    separated = jnp.any(c1 < -margin) | jnp.any(c2 < -margin)
    face_pen = jnp.stack([c1[0], c2[0], c1[1], c2[1], c1[2], c2[2]])
    face_code = jnp.stack([c for i in range(3) for c in (i + 3 * (pos21[i] < 0),
                                                          i + 3 * (pos12[i] < 0) + 6)])
    k = jnp.argmin(face_pen)  # first minimum = C's sequential strict "<"
    pen, code = face_pen[k], face_code[k]
    cle1 = jnp.int32(0)
    cle2 = jnp.int32(0)
    clnorm = jnp.zeros(3, dt)
    inn = jnp.bool_(False)
    # ---- the 9 edge-edge axes, sequential as in C (threshold pen * (1 - 1e-12))
    eye = jnp.eye(3, dtype=dt)
    for i in range(3):
        for j in range(3):
            t = jnp.cross(eye[i], rott[j])
            nrm = jnp.linalg.norm(t)
            valid = nrm >= _MINVAL
            nrm_safe = jnp.where(valid, nrm, 1.0)
            t = t / nrm_safe
            cc2 = pos21 @ t
            cc3 = sum(s1[kk] * jnp.abs(t[kk]) for kk in range(3) if kk != i)
            cc3 = cc3 + sum(s2[kk] * rotabs[i, 3 - kk - j] for kk in range(3) if kk != j) / nrm_safe
            cc3 = cc3 - jnp.abs(cc2)
            separated = separated | (valid & (cc3 < -margin))
            better = valid & (cc3 < pen * (1 - 1e-12))
            neg = cc2 < 0
            e1 = sum(((t[kk] > 0) ^ neg).astype(jnp.int32) << kk for kk in range(3) if kk != i)
            e2 = sum(((rot[i, 3 - kk - j] > 0) ^ neg ^ ((kk - j + 3) % 3 == 1)).astype(jnp.int32) << kk
                     for kk in range(3) if kk != j)
            pen = jnp.where(better, cc3, pen)
            code = jnp.where(better, 12 + 3 * i + j, code)
            cle1 = jnp.where(better, e1, cle1)
            cle2 = jnp.where(better, e2, cle2)
            clnorm = jnp.where(better, t, clnorm)
            inn = jnp.where(better, neg, inn)
    face_rot = jnp.asarray(_FACE_ROT, dt)
    bit = lambda v, b: ((v >> b) & 1).astype(bool)

    # ---- face path (code < 12): reference face of box 1 (q2 = 0) or box 2 (q2 = 1)
    q1, q2 = code % 6, (code // 6) == 1
    R = face_rot[jnp.clip(q1, 0, 5)]
    r = jnp.where(q2, R @ rott, R @ rot)  # other box's axes as columns, face frame
    p = jnp.where(q2, R @ pos12, R @ pos21)
    ss = jnp.abs(jnp.where(q2, R @ s2, R @ s1))  # reference half-sizes (lx, ly, hz)
    s = jnp.where(q2, s1, s2)  # other box's half-sizes
    rt = r.T
    p = p.at[2].add(-ss[2])
    down = r[2] < 0
    sgn = jnp.where(down, 1.0, -1.0).astype(dt)
    lp = p + (rt * (s * sgn)[:, None]).sum(0)  # deepest corner of the other box
    flat = jnp.abs(r[2]) < 0.5
    nflat = flat.sum()
    first = jnp.argmax(flat)
    last = 2 - jnp.argmax(flat[::-1])
    edge = rt * (s * jnp.where(down, -2.0, 2.0).astype(dt))[:, None]
    e_a, e_b = edge[first], edge[last]
    P0, P3, P4 = lp, lp + e_a, lp + e_b
    P5 = P3 + e_b
    orig = jnp.stack([P0, P0, P3, P4])
    dirs = jnp.stack([e_a, e_b, e_b, e_a])
    lvalid = jnp.stack([nflat >= 1, nflat >= 2, nflat >= 2, nflat >= 2])
    f_pts, f_ok = [], []
    for t, q, l, cc, ok, i in _clip_rect(orig, dirs, lvalid, ss):
        f_pts.append(orig[i] + dirs[i] * t)
        f_ok.append(ok)
    a, b, c, d = e_a[0], e_b[0], e_a[1], e_b[1]
    det = a * d - b * c
    det_safe = jnp.where(det == 0, 1.0, det)
    for i in range(4):
        llx = ss[0] if i // 2 else -ss[0]
        lly = ss[1] if i % 2 else -ss[1]
        x, y = llx - P0[0], lly - P0[1]
        u, v = (x * d - y * b) / det_safe, (y * a - x * c) / det_safe
        f_ok.append((nflat == 2) & (u > 0) & (v > 0) & (u < 1) & (v < 1))
        f_pts.append(jnp.stack([llx, lly, P0[2] + u * e_a[2] + v * e_b[2]]))
    for i, (P, need) in enumerate(((P0, 0), (P3, 1), (P4, 2), (P5, 2))):
        inside = (P[0] > -ss[0]) & (P[0] < ss[0]) & (P[1] > -ss[1]) & (P[1] < ss[1])
        f_ok.append((nflat >= need) & (inside if i else True))
        f_pts.append(P)
    f_pts = jnp.stack(f_pts)
    f_ok = jnp.stack(f_ok) & (f_pts[:, 2] <= margin)
    f_dist = 0.5 * f_pts[:, 2]
    f_local = f_pts.at[:, 2].set(0.5 * f_pts[:, 2] + ss[2])
    rw = jnp.where(q2, m2, m1) @ R.T
    f_pos = f_local @ rw.T + jnp.where(q2, p2, p1)
    f_normal = jnp.where(q2, -1.0, 1.0).astype(dt) * rw[:, 2]

    # ---- edge path (code >= 12): edge q1 of box 1 against edge q2 of box 2
    ce = jnp.clip(code - 12, 0, 8)
    eq1, eq2 = ce // 3, ce % 3
    oth = jnp.asarray(_OTHER_AXES)
    ax1, ax2 = oth[eq2, 0], oth[eq2, 1]
    swap = rotabs[eq1, ax1] < rotabs[eq1, ax2]
    ax1, ax2 = jnp.where(swap, ax2, ax1), jnp.where(swap, 3 - eq2 - ax2, ax2)
    pax1, pax2 = oth[eq1, 0], oth[eq1, 1]
    swapp = jnp.abs(rott[eq2, pax1]) < jnp.abs(rott[eq2, pax2])
    pax1, pax2 = jnp.where(swapp, pax2, pax1), jnp.where(swapp, 3 - eq1 - pax2, pax2)
    clface = jnp.where(bit(cle1, pax2), pax2, pax2 + 3)
    R = face_rot[clface]
    p = R @ pos21
    rnorm = R @ clnorm
    r = R @ rot
    es = jnp.abs(R.T @ s1)
    rt = r.T
    p = p.at[2].add(-es[2])
    sg = lambda cond: jnp.where(cond, 1.0, -1.0).astype(dt)
    off2 = rt[ax2] * s2[ax2] * sg(bit(cle2, ax2))
    base0 = p + rt[ax1] * s2[ax1] * sg(bit(cle2, ax1)) + off2
    base2 = p - rt[ax1] * s2[ax1] * sg(bit(cle2, ax1)) + off2
    along = rt[eq2] * s2[eq2]
    pu = jnp.stack([base0 + along, base0 - along, base2 + along, base2 - along])
    axi0, axi1, axi2 = pu[0], pu[1] - pu[0], pu[2] - pu[0]
    rn_ok = jnp.abs(rnorm[2]) >= _MINVAL
    rn2 = jnp.where(rn_ok, rnorm[2], 1.0)
    innorm = (1 / rn2) * jnp.where(inn, -1.0, 1.0).astype(dt)
    proj = pu + rnorm[None] * (-pu[:, 2] / rn2)[:, None]
    pts0, pts1, pts2 = proj[0], proj[1] - proj[0], proj[2] - proj[0]
    orig = jnp.stack([pts0, pts0, pts0 + pts1, pts0 + pts2])
    dirs = jnp.stack([pts1, pts2, pts2, pts1])
    uorig = jnp.stack([axi0, axi0, axi0 + axi1, axi0 + axi2])
    udirs = jnp.stack([axi1, axi2, axi2, axi1])
    e_pts, e_ok, e_depth = [], [], []
    for t, q, l, cc, ok, i in _clip_rect(orig, dirs, jnp.ones(4, bool), es):
        ok = ok & ~((uorig[i, 2] + udirs[i, 2] * t) * innorm > margin)
        pt = 0.5 * uorig[i] + 0.5 * t * udirs[i]
        pt = pt.at[q].add(0.5 * l).at[1 - q].add(0.5 * cc)
        e_pts.append(pt)
        e_ok.append(ok)
        e_depth.append(pt[2] * innorm * 2)
    nl = sum(o.astype(jnp.int32) for o in e_ok)
    a, b, c, d = pts1[0], pts2[0], pts1[1], pts2[1]
    cdet = a * d - b * c  # C reuses this variable for the squared distance below (kept)
    n_corner = jnp.int32(0)
    for i in range(4):
        llx = es[0] if i // 2 else -es[0]
        lly = es[1] if i % 2 else -es[1]
        x, y = llx - pts0[0], lly - pts0[1]
        cs = jnp.where(cdet == 0, 1.0, cdet)
        u, v = (x * d - y * b) / cs, (y * a - x * c) / cs
        uo, vo = (u < 0) | (u > 1), (v < 0) | (v > 1)
        take = jnp.where(nl == 0, ~(uo & vo), ~(uo | vo))
        u, v = jnp.clip(u, 0, 1), jnp.clip(v, 0, 1)
        tmp1 = pu[0] * (1 - u - v) + pu[1] * u + pu[2] * v
        corner = jnp.stack([llx, lly, jnp.zeros((), dt)])
        dsq = jnp.sum((corner - tmp1) ** 2)
        cdet = jnp.where(take, dsq, cdet)
        ok = take & ~((tmp1[2] > 0) & (dsq > margin * margin))
        e_pts.append(0.5 * (corner + tmp1))
        e_ok.append(ok)
        e_depth.append(jnp.sqrt(dsq) * jnp.where(tmp1[2] < 0, -1.0, 1.0).astype(dt))
        n_corner = n_corner + ok.astype(jnp.int32)
    nf = nl + n_corner
    for i in range(4):
        x, y = proj[i, 0], proj[i, 1]
        xo, yo = (x < -es[0]) | (x > es[0]), (y < -es[1]) | (y > es[1])
        take = jnp.where(nl == 0, jnp.where(nf == 0, True, ~(xo & yo)), ~(xo | yo))
        ex = jnp.maximum(proj[i, :2] - es[:2], 0) + jnp.minimum(proj[i, :2] + es[:2], 0)
        dsq = jnp.sum(ex ** 2) + (pu[i, 2] * innorm) ** 2
        ok = take & ~((pu[i, 2] > 0) & (dsq > margin * margin))
        pt = jnp.concatenate([0.5 * jnp.clip(proj[i, :2], -es[:2], es[:2]), jnp.zeros(1, dt)])
        e_pts.append(pt + 0.5 * pu[i])
        e_ok.append(ok)
        e_depth.append(jnp.sqrt(dsq) * jnp.where(pu[i, 2] < 0, -1.0, 1.0).astype(dt))
    e_pts = jnp.stack(e_pts)
    e_ok = jnp.stack(e_ok) & rn_ok
    e_dist = jnp.stack(e_depth)
    rw = m1 @ R.T
    e_pos = e_pts.at[:, 2].add(es[2]) @ rw.T + p1
    e_normal = (rw @ rnorm) * jnp.where(inn, -1.0, 1.0).astype(dt)

    is_edge = code >= 12
    dist = jnp.where(is_edge, e_dist, f_dist)
    pos = jnp.where(is_edge, e_pos, f_pos)
    normal = jnp.where(is_edge, e_normal, f_normal)
    ok = jnp.where(is_edge, e_ok, f_ok) & ~separated
    # C's mj_collideGeoms drops a box-box contact if a later one has exactly the same pos
    n = ok.shape[0]
    same = jnp.all(pos[:, None, :] == pos[None, :, :], axis=-1) & ok[None, :]
    later = jnp.arange(n)[None, :] > jnp.arange(n)[:, None]
    ok = ok & ~jnp.any(same & later, axis=1)
    return dist, pos, normal, ok


def _c_frame_from_normal(n):
    """mju_makeFrame for a normal-only frame: tangent hint (0,1,0), or (0,0,1) if |n_y| >= 0.5
    (the projection is mjx_fixes' port of mju_makeFrame)."""
    n = n / jnp.linalg.norm(n)
    hint = jnp.where(jnp.abs(n[1]) < 0.5, jnp.array([0.0, 1.0, 0.0], n.dtype),
                     jnp.array([0.0, 0.0, 1.0], n.dtype))
    return c_frame(n, hint)[0]


def _box_box_slots(p1, m1, s1, p2, m2, s2, margin, ncon=_BOX_NCON):
    """C's contacts in ``ncon`` fixed slots: the first ``ncon`` in C's order, or the
    ``ncon`` deepest if C finds more; empty slots get dist 1e6 (never active)."""
    dist, pos, normal, ok = _box_box_c(p1, m1, s1, p2, m2, s2, margin)
    n = ok.sum()
    idx = jnp.arange(dist.shape[0], dtype=dist.dtype)
    key = jnp.where(ok, jnp.where(n > ncon, dist, idx), jnp.inf)
    sel = jnp.argsort(key)[:ncon]
    okk = ok[sel]
    normal = jnp.where(jnp.linalg.norm(normal) > 0.5, normal, jnp.array([0.0, 0.0, 1.0], normal.dtype))
    frame = jnp.tile(_c_frame_from_normal(normal)[None], (ncon, 1, 1))
    return jnp.where(okk, dist[sel], 1e6), pos[sel], frame


def box_box_collider(m, d, key, geom):
    """MJX collision-table entry for (BOX, BOX) running :func:`_box_box_c` per pair."""
    g1, g2 = geom.T
    margin = jnp.maximum(m.geom_margin[g1], m.geom_margin[g2])
    dist, pos, frame = jax.vmap(_box_box_slots)(
        d.geom_xpos[g1], d.geom_xmat[g1], m.geom_size[g1],
        d.geom_xpos[g2], d.geom_xmat[g2], m.geom_size[g2], margin)
    return dist.reshape(-1), pos.reshape(-1, 3), frame.reshape(-1, 3, 3)


box_box_collider.ncon = _BOX_NCON


def c_box_box_colliders() -> dict:
    """{(BOX, BOX): :func:`box_box_collider`}: the entry a backend puts in MJX's collision
    table for its own calls (``mjx_fixes.fixed_mjx``), or {} where mujoco-mjx is not 3.3.x,
    whose C collider it reproduces (later C versions changed it).

    Contact slots stay 4 per box pair (same data layout as stock MJX; C never produced
    more than 4 per pair in the scripted peg-insert episodes measured). Explicit ``<pair>``
    margins are not used (the margin is the geoms' max, as C's dynamic pairs; Meta-World
    has no explicit pairs).
    """
    if not pinned_mjx("C box-box collider (MJX's own box-box stays)"):
        return {}
    from mujoco.mjx._src.types import GeomType
    return {(GeomType.BOX, GeomType.BOX): box_box_collider}
