#!/usr/bin/env python3
"""How much of the target pose can be read from z_t: linear probes on the privileged-pose learner's replay.

The design table's P cells (`train specialist --privileged-pose`) store s = (z_t, q_t, pose) for every transition
in RUN/specialist-pickup.train/state/{offline,online}.bin (format: routerlt-learn's replay buffer, `RLTRPLY1`).
This fits ridge regressions pose ← z_t, pose ← (z_t, q_t) and pose ← q_t on 80 % of the states (held out: every fifth block
of 200 consecutive states, so neighbouring states of one episode rarely sit on both sides of the split) and prints the held-out RMSE of each pose component (cm,
cm, cm, rad) beside its standard deviation, i.e. the error of predicting the mean.

    python3 scripts/probe-pose.py runs/design/P-s101 [--d-z 64 --d-q 8]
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
    for i in range(n):
        pos += 8
        l = b[pos]
        pos += 3 + l
        states[i] = np.frombuffer(b, np.float32, sd, pos)
        # state, reference, actions, rewards, next_state, next_reference
        pos += 4 * (sd + cl * ad + l * ad + l + sd + cl * ad)
    if pos != len(b):
        sys.exit(f"{path}: {len(b) - pos} bytes left over (layout changed?)")
    return states


def ridge_rmse(x, y, lam=1e-2):
    test = (np.arange(len(x)) // 200) % 5 == 0
    xm, xs = x[~test].mean(0), x[~test].std(0) + 1e-6
    xn = (x - xm) / xs
    xn = np.hstack([xn, np.ones((len(x), 1), np.float32)])
    a = xn[~test]
    w = np.linalg.solve(a.T @ a + lam * len(a) * np.eye(a.shape[1]), a.T @ y[~test])
    err = xn[test] @ w - y[test]
    return np.sqrt((err**2).mean(0)), y[test].std(0)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("run")
    ap.add_argument("--d-z", type=int, default=64)
    ap.add_argument("--d-q", type=int, default=8)
    args = ap.parse_args()
    parts = [read_replay(f"{args.run}/specialist-pickup.train/state/{k}.bin") for k in ("offline", "online")]
    s = np.vstack(parts)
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
    print("| (std: the mean's error) | " + " | ".join(f"{v:.2f}" for v in sd) + " |")


if __name__ == "__main__":
    main()
