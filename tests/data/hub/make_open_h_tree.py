"""Write ``open_h_tree.json``: a constructed tree listing of the Open-H repository (tests only).

Not recorded from the Hub: it is built from the layout documented in the project's
OPENH_FORMAT.md reference (leaf paths, v2.1 templates, JHU's four cameras, Hamlyn's one colour
camera, ``cautery`` with videos for only some episodes) with a few episodes per leaf, file sizes
of a plausible order (AV1 video of 540x960 at 30 fps, parquet of 16 float32 states) and
made-up object ids (sha1/sha256 of the path). Entries have the shape of the Hub's
``GET /api/datasets/<repo>/tree/<rev>?recursive=true`` answer. Run ``python make_open_h_tree.py``
to regenerate; the output is deterministic.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

COMMIT = "5f1e0c0ffee5f1e0c0ffee5f1e0c0ffee5f1e0c0"
JHU_CAMS = {
    "observation.images.endoscope.left": (540, 960),
    "observation.images.endoscope.right": (540, 960),
    "observation.images.wrist.left": (480, 640),
    "observation.images.wrist.right": (480, 640),
}
HAMLYN_CAMS = {"observation.images.color": (480, 848)}
# leaf -> (episodes listed, episodes with videos, cameras, fps, frames per episode)
LEAVES = {
    "Surgical/jhu/lcsr/arcade/cholecystectomy": (4, 4, JHU_CAMS, 30, 241),
    "Surgical/jhu/imerse/srth_porcine_chole": (5, 5, JHU_CAMS, 30, 127),
    "Surgical/jhu/lcsr/arcade/cautery": (4, 2, JHU_CAMS, 30, 240),
    "Surgical/jhu/imerse/cao_cautery_combined": (6, 6, JHU_CAMS, 30, 67),
    **{
        f"Surgical/hamlyn/{t}": (3, 3, HAMLYN_CAMS, 15 if t == "tissue_lifting" else 30, 542)
        for t in ("knot_tying", "needle_grasp_and_handover", "peg_transfer", "suturing_1",
                  "suturing_2", "tissue_lifting", "tissue_retraction")
    },
}  # fmt: skip
DATA = "data/chunk-{episode_chunk:03d}/episode_{episode_index:06d}.parquet"
VIDEO = "videos/chunk-{episode_chunk:03d}/{video_key}/episode_{episode_index:06d}.mp4"


def _oid(path: str) -> str:
    return hashlib.sha1(path.encode(), usedforsecurity=False).hexdigest()


def _entry(path: str, size: int, lfs: bool) -> dict:
    e = {"type": "file", "oid": _oid(path), "size": size, "path": path}
    if lfs:
        e["lfs"] = {
            "oid": hashlib.sha256(path.encode()).hexdigest(),
            "size": size,
            "pointerSize": 134,
        }
    return e


def _info(leaf: str, n: int, n_frames: int, cams: dict, fps: int) -> dict:
    hamlyn = "hamlyn" in leaf
    feats: dict = {}
    if hamlyn:
        for side in ("left", "right"):
            feats[f"observation.state.{side}_arm_cartesian"] = {
                "dtype": "float32",
                "shape": [8],
                "names": None,
            }
    else:
        feats["observation.state"] = {
            "dtype": "float32",
            "shape": [16],
            "names": [["psm1_pose.position.x"]],
        }
        feats["action"] = {"dtype": "float32", "shape": [16], "names": [["psm1_sp.position.x"]]}
    for key, (h, w) in cams.items():
        feats[key] = {
            "dtype": "video",
            "shape": [h, w, 3],
            "names": ["height", "width", "channels"],
            "info": {"video.codec": "av1", "video.fps": fps},
        }
    for k in ("timestamp",):
        feats[k] = {"dtype": "float32", "shape": [1], "names": None}
    for k in ("frame_index", "episode_index", "index", "task_index"):
        feats[k] = {"dtype": "int64", "shape": [1], "names": None}
    return {"codebase_version": "v2.1", "robot_type": "dvrk", "total_episodes": n,
            "total_frames": n * n_frames, "total_tasks": 1, "total_videos": n * len(cams),
            "total_chunks": 1, "chunks_size": 1000, "fps": fps, "splits": {"train": f"0:{n}"},
            "data_path": DATA, "video_path": VIDEO, "features": feats}  # fmt: skip


def build() -> dict:
    tree: list[dict] = []
    infos: dict = {}
    for leaf, (n, n_video, cams, fps, frames) in LEAVES.items():
        info = _info(leaf, n, frames, cams, fps)
        infos[leaf] = info
        meta = {"info.json": len(json.dumps(info, indent=4)), "episodes.jsonl": 61 * n,
                "tasks.jsonl": 48, "episodes_stats.jsonl": 3900 * n}  # fmt: skip
        if "hamlyn" not in leaf:
            meta["modality.json"] = 1187
        for name, size in meta.items():
            tree.append(_entry(f"{leaf}/meta/{name}", size, lfs=False))
        for e in range(n):
            tree.append(_entry(f"{leaf}/{DATA.format(episode_chunk=0, episode_index=e)}",
                               52_000 + 190 * frames + 37 * e, lfs=True))  # fmt: skip
            if e >= n_video:
                continue
            for key, (h, w) in cams.items():
                size = int(frames * h * w * 0.028) + 1_009 * e
                path = VIDEO.format(episode_chunk=0, video_key=key, episode_index=e)
                tree.append(_entry(f"{leaf}/{path}", size, lfs=True))
    tree.sort(key=lambda x: x["path"])
    return {
        "note": "Constructed from the documented Open-H layout, not recorded from the Hub; "
        "a few episodes per leaf; object ids are made up. See make_open_h_tree.py.",
        "repo_id": "nvidia/PhysicalAI-Robotics-Open-H-Embodiment",
        "commit": COMMIT,
        "tree": tree,
        "info": infos,
    }


if __name__ == "__main__":
    out = Path(__file__).with_name("open_h_tree.json")
    out.write_text(json.dumps(build(), indent=1, sort_keys=True) + "\n")
    print(f"wrote {out}")
