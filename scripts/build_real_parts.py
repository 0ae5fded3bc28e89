#!/usr/bin/env python3
"""Decompose every real object into its convex collision parts and ship them.

For each object of ``bidex_common/objects/real/manifest.json`` the committed mesh goes through
the user-mesh pipeline's decomposition (``bidex_common.objects.user``: CoACD, redone finer while
the parts bulge more than ``BULGE_LIMIT_MM`` past the mesh), and the parts are written to
``bidex_common/objects/real/parts/<mesh stem>.npz`` with the setting kept, every setting tried
and the parts' deviation from the mesh. Loading a real object takes these parts instead of
running CoACD, so every machine judges a grasp against the same shape, and the labels made on
them (datagen shards record the parts' hash) stay valid wherever they are used. Objects whose
decomposition fails are listed in ``parts/failed.json`` with the reason, and stay unloadable.

Needs only the committed meshes (not the Debian package). CoACD takes seconds for most objects
and up to about four minutes for the few that need the finest setting; decompositions are
cached (``~/.cache/bidex``), so a rerun is quick.

Usage::

    .venv/bin/python scripts/build_real_parts.py [--workers 2] [--objects real/bowl/003 ...]
"""

from __future__ import annotations

import argparse
import json
import sys
import warnings
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from bidex_common.objects.real import (  # noqa: E402
    PARTS_DIR,
    REAL_DIR,
    real_parts_path,
    real_record,
    real_records,
)

FAILED_PATH = PARTS_DIR / "failed.json"


def build_one(object_id: str) -> dict:
    """Decompose one object and write its parts file; its summary row."""
    from bidex_common.objects.asset import ObjectError
    from bidex_common.objects.user import decompose_mesh_file, mesh_key, save_parts

    warnings.simplefilter("ignore")  # the bulge warnings are what the row reports
    rec = real_record(object_id)
    mesh, extent = REAL_DIR / rec["mesh"], float(rec["extent_m"])
    try:
        parts, deviation, decomposition = decompose_mesh_file(mesh, extent, name=object_id)
    except ObjectError as exc:
        return {"id": object_id, "error": str(exc)}
    save_parts(real_parts_path(object_id), parts, decomposition, deviation,
               mesh_key(mesh, extent))  # fmt: skip
    return {"id": object_id, "parts": len(parts), "kept": decomposition.get("kept"),
            "bulge_max_mm": deviation["bulge_max_mm"]}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--objects", nargs="+", help="only these ids (default: the whole set)")
    args = ap.parse_args(argv)
    ids = args.objects or [r["id"] for r in real_records()]
    failed = json.loads(FAILED_PATH.read_text()) if FAILED_PATH.exists() else {}
    with ProcessPoolExecutor(args.workers) as pool:
        for row in pool.map(build_one, ids):
            if "error" in row:
                failed[row["id"]] = row["error"]
                real_parts_path(row["id"]).unlink(missing_ok=True)
                print(f"{row['id']}: FAILED: {row['error']}", flush=True)
                continue
            failed.pop(row["id"], None)
            print(f"{row['id']}: {row['parts']} parts, bulge {row['bulge_max_mm']:.1f} mm "
                  f"(threshold {row['kept']['threshold']}, {row['kept']['max_hulls']} hulls, "
                  f"preprocess {row['kept']['preprocess']})", flush=True)
    PARTS_DIR.mkdir(parents=True, exist_ok=True)
    FAILED_PATH.write_text(json.dumps(dict(sorted(failed.items())), indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
