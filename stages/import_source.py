"""DVC stage import@<source>: import one source from params.yaml into an imported store.

    python stages/import_source.py SOURCE OUT.zarr

Thin by design: parse arguments, read `sources.<SOURCE>`, call the library, and turn a known
error into one line on stderr with exit status 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from pipeline.config import BagSourceConfig, load_params, to_dict
from pipeline.errors import ConfigError, S2Error


def run(source: str, out: Path, params_file: Path) -> None:
    params = load_params(params_file)
    if source not in params.sources:
        known = ", ".join(params.sources) or "none"
        raise ConfigError(f"{params_file}: no source {source!r} under sources (known: {known})")
    cfg = params.sources[source]
    out.parent.mkdir(parents=True, exist_ok=True)
    if isinstance(cfg, BagSourceConfig):
        from pipeline.sources.rosbag import import_bags

        import_bags([Path(cfg.path)], out, cfg, force=True, progress=True)
    else:
        from pipeline.sources.hdf5 import import_hdf5

        import_hdf5(
            cfg.path,
            out,
            cameras=cfg.cameras,
            lowdim=cfg.lowdim,
            filter_key=cfg.filter_key,
            force=True,
            progress=True,
            params=to_dict(cfg),
        )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("source", help="name of the source under `sources` in params.yaml")
    ap.add_argument("out", type=Path, help="output store (its path lives in dvc.yaml)")
    ap.add_argument("--params", type=Path, default=Path("params.yaml"))
    args = ap.parse_args(argv)
    try:
        run(args.source, args.out, args.params)
    except S2Error as exc:
        print(f"import@{args.source}: error: {exc}", file=sys.stderr)
        return 2
    print(f"import@{args.source}: wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
