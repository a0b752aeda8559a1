"""A plain vectorised numpy implementation of the paper's method (eqs. 1–16), written for
the benchmarks as a yardstick of speed: the whole swarm in arrays, no messages, no
recording, an ideal radio (full maps exchanged within Rc, one tick late).

It follows the same equations as antiflock's ``antiflock`` policy — the sensor disk
marks stamps (eq. 2), maps merge by element-wise max (eq. 3), the benefit of eq. 12, the
candidate set and argmax of eq. 13 with the tie-break of eq. 14, the collision,
decentering, selfish and boundary terms (eqs. 7–10, 15), eq. 16 and the turn rate of
eq. 6 — but it is not bit-identical to it (ties, float order): it is a yardstick for
speed, checked only to cover the area about as fast.
"""

from __future__ import annotations

import numpy as np

from antiflock_agents.geometry import Grid
from antiflock_agents.params import Params


class NumpySwarm:
    def __init__(self, p: Params, poses: np.ndarray) -> None:
        self.p = p
        g = Grid.from_params(p)
        self.cx, self.cy = g.cx, g.cy
        self.n = poses.shape[0]
        self.x, self.y, self.phi = (poses[:, 0].copy(), poses[:, 1].copy(), poses[:, 2].copy())
        self.maps = np.zeros((self.n, g.size), dtype=np.uint32)
        self.sent = self.maps.copy()
        self.adj = np.zeros((self.n, self.n), dtype=bool)  # who heard whom (sent last tick, within Rc)
        self.hx, self.hy = self.x.copy(), self.y.copy()  # the poses sent last tick, as heard
        self.tx, self.ty = self.x.copy(), self.y.copy()  # previous targets (eq. 12's p_i^s)
        self.tick = 0

    def coverage(self) -> float:
        return float(np.count_nonzero(self.maps.max(axis=0))) / self.maps.shape[1]

    def step(self) -> None:
        p, k, n = self.p, self.tick, self.n
        cx, cy, x, y = self.cx, self.cy, self.x, self.y
        # eq. 3: merge the maps heard last tick (full maps, within Rc)
        for i in range(n):
            if self.adj[i].any():
                np.maximum(self.maps[i], self.sent[self.adj[i]].max(axis=0), out=self.maps[i])
        # eq. 2: the sensor disk
        d2 = (cx[None, :] - x[:, None]) ** 2 + (cy[None, :] - y[:, None]) ** 2
        np.copyto(self.maps, np.uint32(k + 1), where=d2 < p.Rs * p.Rs)
        # the neighbours as heard: their poses of last tick, within Rc then
        nb = self.adj
        hx, hy = self.hx, self.hy
        dx = x[:, None] - hx[None, :]
        dy = y[:, None] - hy[None, :]
        dist = np.hypot(dx, dy)
        d2n = (cx[None, :] - hx[:, None]) ** 2 + (cy[None, :] - hy[:, None]) ** 2
        # eq. 12: benefit
        ds = np.sqrt((cx[None, :] - self.tx[:, None]) ** 2 + (cy[None, :] - self.ty[:, None]) ** 2)
        lam = ((k + 1.0 - self.maps) * p.T) * (p.rho + (1.0 - p.rho) * np.exp(-p.alpha * np.sqrt(d2) - p.beta * ds))
        # eq. 13: candidates beyond Rs and no closer to a neighbour
        cand = d2 > p.Rs * p.Rs
        for i in range(n):
            if nb[i].any():
                cand[i] &= (d2n[nb[i]] >= d2[i]).all(axis=0)
        empty = ~cand.any(axis=1)
        cand[empty] = (d2[empty] > p.Rs * p.Rs)
        lam = np.where(cand, lam, -np.inf)
        best = lam.max(axis=1)
        target = np.argmax(lam, axis=1)
        for i in np.flatnonzero((lam == best[:, None]).sum(axis=1) > 1):  # eq. 14 where tied
            ties = np.flatnonzero(lam[i] == best[i])
            c, s = np.cos(self.phi[i]), np.sin(self.phi[i])
            ex, ey = cx[ties] - x[i], cy[ties] - y[i]
            th = np.arctan2(c * ey - s * ex, c * ex + s * ey)
            a = np.abs(th)
            keep = a == a.min()
            if keep.sum() > 1 and (th[keep] < 0).any():
                keep &= th < 0
            ties = ties[keep]
            target[i] = ties[np.argmin(d2[i, ties])]
        self.tx, self.ty = cx[target], cy[target]
        # eqs. 7–10, 15, 16
        with np.errstate(invalid="ignore", divide="ignore"):
            z = np.where(nb, dist, np.inf)
            s = np.where(z < p.d_o, 1.0 + np.cos(np.pi * (z + p.d_o) / (2.0 * p.d_o)), 0.0)
            eox = np.nansum(np.where(z < p.d_o, s * dx / z, 0.0), axis=1)
            eoy = np.nansum(np.where(z < p.d_o, s * dy / z, 0.0), axis=1)
            cnt = nb.sum(axis=1)
            mx = np.where(cnt > 0, (nb * hx[None, :]).sum(axis=1) / np.maximum(cnt, 1), x)
            my = np.where(cnt > 0, (nb * hy[None, :]).sum(axis=1) / np.maximum(cnt, 1), y)
            zc = np.hypot(x - mx, y - my)
            sc = np.where(zc <= p.d_c, 1.0 + np.cos(np.pi * (zc + p.d_c) / (2.0 * p.d_c)), 0.0)
            ecx = np.where(zc > 0, sc * (x - mx) / zc, 0.0)
            ecy = np.where(zc > 0, sc * (y - my) / zc, 0.0)
            zs = np.hypot(self.tx - x, self.ty - y)
            esx = np.where(zs > 0, (self.tx - x) / zs, 0.0)
            esy = np.where(zs > 0, (self.ty - y) / zs, 0.0)
        bx = np.zeros(n)
        by = np.zeros(n)
        if p.boundary:  # eq. 15 outside Ω: towards the centre, and inwards from the boundary
            W, H, L = p.area_w, p.area_h, p.layer
            out = (x < L) | (x > W - L) | (y < L) | (y > H - L)
            ux, uy = W / 2 - x, H / 2 - y
            un = np.maximum(np.hypot(ux, uy), 1e-12)
            inside = (x >= 0) & (x <= W) & (y >= 0) & (y <= H)
            gaps = np.stack([x, W - x, y, H - y])
            dirs = np.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])[np.argmin(gaps, axis=0)]
            qx, qy = np.clip(x, 0, W) - x, np.clip(y, 0, H) - y
            qn = np.maximum(np.hypot(qx, qy), 1e-12)
            ix = np.where(inside, dirs[:, 0], qx / qn)
            iy = np.where(inside, dirs[:, 1], qy / qn)
            bx = np.where(out, p.q_m * ux / un + p.q_b * ix, 0.0)
            by = np.where(out, p.q_m * uy / un + p.q_b * iy, 0.0)
        kb = p.k_b if p.boundary else 0.0
        ddx = p.k_o * eox + p.k_c * ecx + p.k_s * esx + kb * bx
        ddy = p.k_o * eoy + p.k_c * ecy + p.k_s * esy + kb * by
        c, s_ = np.cos(self.phi), np.sin(self.phi)
        theta = np.arctan2(c * ddy - s_ * ddx, c * ddx + s_ * ddy)
        w = np.clip(p.k_w * theta, -p.w_max, p.w_max)
        # the radio: maps sent now are heard next tick by those within Rc
        self.sent[:] = self.maps
        self.adj = (np.hypot(x[:, None] - x[None, :], y[:, None] - y[None, :]) <= p.Rc) & ~np.eye(n, dtype=bool)
        self.hx, self.hy = x, y
        # kinematics (eq. 1)
        self.x = x + p.v * p.T * np.cos(self.phi)
        self.y = y + p.v * p.T * np.sin(self.phi)
        self.phi = self.phi + p.T * w
        self.tick += 1
