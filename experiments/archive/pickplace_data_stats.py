"""What a generated pick-place dataset holds: success, grasps, object moves and state
coverage, over all episodes and by quarter of the generator's quality ramp.

    python experiments/archive/pickplace_data_stats.py .data/pickplace-rp-s0.hdf5 > stats.json

A grasp is the object lifted 2 cm above its start while within 5 cm of the hand; coverage
counts the 2 cm voxels the hand and the object visit. Our generated data, not the
paper's (yoo2022skills).
"""
from __future__ import annotations

import json
import sys

import h5py
import numpy as np

HAND, GAP, OBJECT = slice(0, 3), 3, slice(4, 7)     # metaworld v3 obs[:18] layout


def voxels(points: np.ndarray, edge: float) -> int:
    return len(np.unique(np.floor(points.reshape(-1, 3) / edge).astype(int), axis=0))


def block(obs, success, reward, idx) -> dict:
    hand, obj = obs[idx][..., HAND], obs[idx][..., OBJECT]
    lift = obj[..., 2] - obj[:, :1, 2]
    grasp = (lift > 0.02) & (np.linalg.norm(hand - obj, axis=-1) < 0.05)
    moved = np.linalg.norm(obj - obj[:, :1], axis=-1) > 0.02
    return {"episodes": int(len(idx)), "success_any": float(success[idx].max(1).mean()),
            "success_final": float(success[idx, -1].mean()),
            "return_mean": float(reward[idx].sum(1).mean()),
            "episodes_with_grasp": float(grasp.any(1).mean()),
            "steps_grasped": float(grasp.mean()),
            "episodes_object_moved": float(moved.any(1).mean()),
            "hand_voxels_2cm": voxels(hand, 0.02), "object_voxels_2cm": voxels(obj, 0.02)}


def main(path: str, episode_length: int = 200) -> dict:
    with h5py.File(path, "r") as f:
        obs, success, reward = (f[k][:] for k in ("observations", "infos/success", "rewards"))
    n = len(obs) // episode_length
    obs = obs[:n * episode_length].reshape(n, episode_length, -1)
    success = success[:n * episode_length].reshape(n, episode_length)
    reward = reward[:n * episode_length].reshape(n, episode_length)
    return {"data": "generated (ours)", "file": path,
            "all": block(obs, success, reward, np.arange(n)),
            "by_quartile": [block(obs, success, reward, q)
                            for q in np.array_split(np.arange(n), 4) if len(q)]}


if __name__ == "__main__":
    print(json.dumps(main(sys.argv[1]), indent=1))
