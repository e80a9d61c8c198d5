#!/usr/bin/env python3
"""How much of the target pose can be read from z_t: linear probes on the privileged-pose learner's replay.

The design table's P cells (`train specialist --privileged-pose`) store s = (z_t, q_t, pose) for every transition
in RUN/specialist-pickup.train/state/{offline,online}.bin (format: routerlt-learn's replay buffer, `RLTRPLY1`).
This fits ridge regressions pose ← z_t, pose ← (z_t, q_t) and pose ← q_t on 80 % of the states (held out: every
fifth block of 200 consecutive states, so neighbouring states of one episode rarely sit on both sides of the split)
and prints the held-out RMSE of each pose component (cm, cm, cm, rad) beside its standard deviation, i.e. the error
of predicting the mean. With --mlp it also fits a 2×256 MLP reader (a nonlinear read, like the learner's networks).
A second table reads the pose at t + C from the transition's s' alone and from s' with s (two views of the item).

    python3 scripts/probe-pose.py runs/design/P-s101 [--d-z 64 --d-q 8] [--mlp]
"""
import argparse
import struct
import sys

import numpy as np


def read_replay(path):
    b = open(path, "rb").read()
    if b[:8] != b"RLTRPLY1":
        sys.exit(f"{path}: not a routerlt replay file")
    sd, cl, ad, _cap, _head, n, _pushed = struct.unpack_from("<7Q", b, 8)
    pos = 8 + 7 * 8
    states = np.empty((n, sd), np.float32)
    nexts = np.empty((n, sd), np.float32)
    for i in range(n):
        pos += 8
        l = b[pos]
        pos += 3 + l
        states[i] = np.frombuffer(b, np.float32, sd, pos)
        # state, reference, actions, rewards, next_state, next_reference
        nexts[i] = np.frombuffer(b, np.float32, sd, pos + 4 * (sd + cl * ad + l * ad + l))
        pos += 4 * (sd + cl * ad + l * ad + l + sd + cl * ad)
    if pos != len(b):
        sys.exit(f"{path}: {len(b) - pos} bytes left over (layout changed?)")
    return states, nexts


def ridge_rmse(x, y, lam=1e-2):
    test = (np.arange(len(x)) // 200) % 5 == 0
    xm, xs = x[~test].mean(0), x[~test].std(0) + 1e-6
    xn = (x - xm) / xs
    xn = np.hstack([xn, np.ones((len(x), 1), np.float32)])
    a = xn[~test]
    w = np.linalg.solve(a.T @ a + lam * len(a) * np.eye(a.shape[1]), a.T @ y[~test])
    err = xn[test] @ w - y[test]
    return np.sqrt((err**2).mean(0)), y[test].std(0)


def mlp_rmse(x, y, seed=0, hidden=256, epochs=300, lr=1e-3, batch=128):
    """A 2×`hidden` ReLU MLP regression (Adam, numpy), trained on the blocks the ridge trains on less every fifth
    block from the second (validation), evaluated on the ridge's held-out blocks at the epoch that is best on
    validation: a nonlinear reader of what the learner's own 2×256 networks could decode."""
    blk = (np.arange(len(x)) // 200) % 5
    test, val = blk == 0, blk == 1
    train = ~test & ~val
    xm, xs = x[train].mean(0), x[train].std(0) + 1e-6
    ym, ys = y[train].mean(0), y[train].std(0) + 1e-6
    xn, yn = ((x - xm) / xs).astype(np.float64), ((y - ym) / ys).astype(np.float64)
    rng = np.random.default_rng(seed)
    dims = [x.shape[1], hidden, hidden, y.shape[1]]
    w = [rng.normal(0, np.sqrt(2 / a), (a, b)) for a, b in zip(dims, dims[1:])]
    b = [np.zeros(d) for d in dims[1:]]
    params = w + b
    m = [np.zeros_like(p) for p in params]
    v = [np.zeros_like(p) for p in params]
    step = 0

    def forward(a):
        hs = [a]
        for i in range(3):
            a = a @ w[i] + b[i]
            if i < 2:
                a = np.maximum(a, 0)
            hs.append(a)
        return hs

    best = (np.inf, None)
    idx = np.flatnonzero(train)
    for epoch in range(epochs):
        rng.shuffle(idx)
        for k in range(0, len(idx), batch):
            j = idx[k : k + batch]
            hs = forward(xn[j])
            g = 2 * (hs[-1] - yn[j]) / hs[-1].size
            gw, gb = [None] * 3, [None] * 3
            for i in (2, 1, 0):
                gw[i], gb[i] = hs[i].T @ g, g.sum(0)
                if i:
                    g = (g @ w[i].T) * (hs[i] > 0)
            step += 1
            for n, (p, gp) in enumerate(zip(params, gw + gb)):
                m[n] = 0.9 * m[n] + 0.1 * gp
                v[n] = 0.999 * v[n] + 0.001 * gp * gp
                p -= lr * (m[n] / (1 - 0.9**step)) / (np.sqrt(v[n] / (1 - 0.999**step)) + 1e-8)
        if epoch % 10 == 9:
            val_err = ((forward(xn[val])[-1] - yn[val]) ** 2).mean()
            if val_err < best[0]:
                best = (val_err, np.sqrt(((forward(xn[test])[-1] - yn[test]) ** 2).mean(0)) * ys)
    return best[1], y[test].std(0)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run")
    ap.add_argument("--d-z", type=int, default=64)
    ap.add_argument("--d-q", type=int, default=8)
    ap.add_argument("--mlp", action="store_true", help="also fit a 2×256 MLP reader (≈ 30 s a row on 4,000 states)")
    args = ap.parse_args()
    parts = [read_replay(f"{args.run}/specialist-pickup.train/state/{k}.bin") for k in ("offline", "online")]
    s = np.vstack([p[0] for p in parts])
    # s' of each transition, with its s: the pose at t + C read from z at t + C alone, or with z and q at t as well
    # (two views of the item from two TCP poses; what a specialist fed the previous chunk's z would see).
    s_next = np.vstack([p[1] for p in parts])
    dz, dq = args.d_z, args.d_q
    if s.shape[1] != dz + dq + 4:
        sys.exit(f"states have {s.shape[1]} values, expected d_z {dz} + d_q {dq} + 4 pose values")
    z, q, pose = s[:, :dz], s[:, dz : dz + dq], s[:, dz + dq :]
    names = ["dx cm", "dy cm", "dz cm", "dyaw rad"]
    print(f"{args.run}: {len(s)} states (held out: every fifth block of 200)")
    print("| input | " + " | ".join(f"RMSE {n}" for n in names) + " |")
    print("|---|" + "---|" * len(names))
    sd = None
    for label, x in [("z_t", z), ("z_t, q_t", np.hstack([z, q])), ("q_t", q)]:
        rmse, sd = ridge_rmse(x, pose)
        print(f"| {label} | " + " | ".join(f"{v:.2f}" for v in rmse) + " |")
    if args.mlp:
        for label, x in [("z_t, MLP", z), ("z_t, q_t, MLP", np.hstack([z, q]))]:
            rmse, _ = mlp_rmse(x, pose)
            print(f"| {label} | " + " | ".join(f"{v:.2f}" for v in rmse) + " |")
    print("| (std: the mean's error) | " + " | ".join(f"{v:.2f}" for v in sd) + " |")
    live = np.abs(s_next).sum(1) > 0  # a terminal transition may store no s'
    z1, q1, pose1 = s_next[live, :dz], s_next[live, dz : dz + dq], s_next[live, dz + dq :]
    z, q = z[live], q[live]
    print("\nThe pose at t + C (the transition's s'):")
    print("| input | " + " | ".join(f"RMSE {n}" for n in names) + " |")
    print("|---|" + "---|" * len(names))
    for label, x in [
        ("z_{t+C}, q_{t+C}", np.hstack([z1, q1])),
        ("z_{t+C}, q_{t+C}, z_t, q_t", np.hstack([z1, q1, z, q])),
    ]:
        rmse, sd = ridge_rmse(x, pose1)
        print(f"| {label} | " + " | ".join(f"{v:.2f}" for v in rmse) + " |")
    print("| (std: the mean's error) | " + " | ".join(f"{v:.2f}" for v in sd) + " |")


if __name__ == "__main__":
    main()
