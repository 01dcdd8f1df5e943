"""Run by .venv-zarr2's Python (zarr 2.18, numcodecs), never by .venv: open a diffusion-policy
export the way diffusion_policy's `ReplayBuffer.copy_from_path(path, store=MemoryStore())`
does (diffusion_policy/common/replay_buffer.py), and save what it then holds.

The calls are theirs, in their order: `zarr.open(path, 'r')`, `zarr.copy_store` of `/meta`
into a `MemoryStore`, then per `data/` key the chunks and compressor compared with the
array's own (kept: `copy_store` of `/data/<key>`, no recompression), `ReplayBuffer.__init__`'s
assertions, and the arrays read back from the memory store. Written to an .npz (no pickle)
with a JSON line on stdout: the compressors, chunks and zarr version seen.

Usage: python zarr2_replay_buffer.py EXPORT.zarr OUT.npz
"""

import json
import os
import sys

import numcodecs
import numpy as np
import zarr


def main(path: str, out: str) -> None:
    assert zarr.__version__.startswith("2."), zarr.__version__
    group = zarr.open(os.path.expanduser(path), "r")  # copy_from_path
    src_store = group.store
    assert isinstance(src_store, zarr.storage.DirectoryStore), type(src_store)
    store = zarr.MemoryStore()
    src_root = zarr.group(src_store)  # copy_from_store
    root = zarr.group(store=store)
    zarr.copy_store(
        source=src_store, dest=store, source_path="/meta", dest_path="/meta", if_exists="replace"
    )
    root.create_group("data", overwrite=True)
    seen = {}
    default = numcodecs.Blosc(cname="lz4", clevel=5, shuffle=numcodecs.Blosc.NOSHUFFLE)
    for key in src_root["data"]:
        value = src_root["data"][key]
        # chunks={} and compressors={}: the array's own, so the copy is a plain store copy
        cks, cpr = value.chunks, value.compressor
        assert cks == value.chunks and cpr == value.compressor
        this_path = "/data/" + key
        zarr.copy_store(
            source=src_store,
            dest=store,
            source_path=this_path,
            dest_path=this_path,
            if_exists="replace",
        )
        seen[key] = {
            "chunks": list(cks),
            "compressor": cpr.get_config() if cpr else None,
            "default_compressor": cpr == default,
        }
    assert "data" in root and "meta" in root and "episode_ends" in root["meta"]  # __init__
    ends = root["meta"]["episode_ends"][:]
    for key, value in root["data"].items():
        assert value.shape[0] == ends[-1], (key, value.shape, ends[-1])
    arrays = {f"data/{k}": v[:] for k, v in root["data"].items()}
    arrays["meta/episode_ends"] = ends
    np.savez(out, **arrays)
    print(
        json.dumps(
            {
                "zarr": zarr.__version__,
                "numcodecs": numcodecs.__version__,
                "arrays": seen,
                "attrs": dict(src_root.attrs),
            }
        )
    )


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
