"""Voting settings against the true keypoints and PVNet's reference scheme (docs/results.md, docs/voting.md).

usage: .venv/bin/python scripts/experiments/vote_settings.py
"""
import sys, time, numpy as np, torch
sys.path.insert(0, "tests/pvnet")  # the test module holds the fields and the reference
from test_voting_reference import _field, reference_pvnet, KEYPOINTS
from pvbench.pvnet.voting import VotingConfig, vote_keypoints
torch.set_num_threads(2)
cfgs = {f"1it,{mp}": VotingConfig(refine_iterations=1, max_pixels=mp) for mp in (1024, 2048, 4096, None)}
cfgs["ref"] = None
res = {}
for noise, out in [(5, 0), (10, 0), (10, 0.2)]:
    row = {}
    for name, cfg in cfgs.items():
        e = []; t = []
        for seed in range(10):
            m, v = _field(noise, out, seed)
            if cfg is None:
                e.append(np.linalg.norm(reference_pvnet(m, v, seed) - KEYPOINTS, axis=1)); continue
            t0 = time.perf_counter()
            vo = vote_keypoints(torch.from_numpy(m), torch.from_numpy(v), None, cfg, torch.Generator().manual_seed(seed))
            t.append(time.perf_counter() - t0)
            e.append(np.linalg.norm(vo.mean.double().numpy() - KEYPOINTS, axis=1))
        row[name] = f"{np.median(e):.3f}/{np.mean(e):.3f} {1000*np.median(t) if t else 0:.1f}ms"
    print(noise, out, row, flush=True)
