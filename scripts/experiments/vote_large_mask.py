"""Voting settings on a 31,000-pixel mask: the test field scaled by S (docs/voting.md).

usage: .venv/bin/python scripts/experiments/vote_large_mask.py 2.8
"""
import sys, time, math, numpy as np, torch
sys.path.insert(0, "tests/pvnet")
import test_voting_reference as T
from pvbench.pvnet.voting import VotingConfig, vote_keypoints
torch.set_num_threads(2)
S = float(sys.argv[1])
T.H, T.W = int(120 * S), int(160 * S)
KP = T.KEYPOINTS * S
def field(noise, out, seed):
    rng = np.random.default_rng(seed)
    ys, xs = np.mgrid[0:T.H, 0:T.W].astype(np.float64)
    mask = ((xs - 80*S) / (42*S)) ** 2 + ((ys - 60*S) / (30*S)) ** 2 < 1
    vertex = np.zeros((18, T.H, T.W), np.float32)
    for k, (kx, ky) in enumerate(KP):
        ang = np.arctan2(ky - ys, kx - xs) + np.deg2rad(noise) * rng.standard_normal((T.H, T.W))
        bad = rng.random((T.H, T.W)) < out
        ang[bad] = rng.uniform(-math.pi, math.pi, int(bad.sum()))
        vertex[2*k] = np.cos(ang) * mask; vertex[2*k+1] = np.sin(ang) * mask
    return mask, vertex
cfgs = {f"1it,{mp}": VotingConfig(refine_iterations=1, max_pixels=mp) for mp in (1024, 4096, 8192, None)}
cfgs["default-old"] = VotingConfig(refine_iterations=2, max_pixels=1024)
for noise, out in [(5, 0), (10, 0), (10, 0.2)]:
    row = {}
    fields = [field(noise, out, s) for s in range(5)]
    print("mask px", int(fields[0][0].sum()))
    for name, cfg in cfgs.items():
        e = []; t = []
        for seed, (m, v) in enumerate(fields):
            t0 = time.perf_counter()
            vo = vote_keypoints(torch.from_numpy(m), torch.from_numpy(v), None, cfg, torch.Generator().manual_seed(seed))
            t.append(time.perf_counter() - t0)
            e.append(np.linalg.norm(vo.mean.double().numpy() - KP, axis=1) / S)
        row[name] = f"{np.median(e):.3f} {1000*np.median(t):.1f}ms"
    e = [np.linalg.norm(T.reference_pvnet(m, v, s, n_hyp=256) - KP, axis=1) / S for s, (m, v) in enumerate(fields)]
    row["ref"] = f"{np.median(e):.3f}"
    print(noise, out, row, flush=True)
