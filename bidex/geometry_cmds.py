"""``bidex geometry``: does the optimiser refine against the shape the simulator collides with?

Per object: the optimiser's distance field (``bidex_refine.object_model.ObjectModel``) against
the exact distance to the collision parts (:mod:`bidex_common.objects.geometry`) on and 1 mm
off the collision surface, and how far the collision parts lie from the visual mesh.
"""

from __future__ import annotations

import argparse

LIMIT_MM = 0.5  # DESIGN.md section 5: optimiser and simulator shapes agree to <= 0.5 mm


def check_object(asset) -> dict:
    """The two measurements of one asset (see the module docstring)."""
    import numpy as np
    import torch

    from bidex_common.objects.geometry import mesh_deviation, surface_disagreement
    from bidex_refine.object_model import ObjectModel

    model = ObjectModel.from_asset(asset)

    def field(q: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            return model.signed_distance(torch.as_tensor(q, dtype=torch.float32)).numpy()

    return {"id": asset.id, "parts": len(asset.convex_parts),
            "field_vs_collision": surface_disagreement(asset.collision, field),
            "collision_vs_mesh": mesh_deviation(asset.mesh, asset.collision)}


def cmd_geometry(args: argparse.Namespace) -> int:
    import warnings

    from tqdm import tqdm

    from bidex.assets import load_asset as _load_asset
    from bidex.provenance import provenance, write_json
    from bidex_common.objects import list_objects

    if args.mesh:
        if args.extent is None:
            raise SystemExit("error: --mesh needs --extent (metres)")
        specs = [args.mesh]
    elif args.objects:
        specs = args.objects
    else:
        specs = [i.id for i in list_objects(args.split, object_set=args.set)]
        if args.limit:
            specs = specs[: args.limit]
    rows = []
    for spec in tqdm(specs, desc="geometry", unit="object", disable=len(specs) < 2):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            asset = _load_asset(spec, args.extent if args.mesh else None)
        rows.append(check_object(asset))
    over = [r["id"] for r in rows if r["field_vs_collision"]["max_mm"] > LIMIT_MM]
    width = max([8] + [len(r["id"]) for r in rows])
    print(f"{'id':<{width}} {'parts':>5} {'field-vs-collision max/p99 mm':>30} "
          f"{'collision bulge/gap past mesh max mm':>37}")
    for r in rows:
        f, m = r["field_vs_collision"], r["collision_vs_mesh"]
        print(f"{r['id']:<{width}} {r['parts']:>5} {f['max_mm']:>21.3f} / {f['p99_mm']:<6.3f} "
              f"{m['bulge_max_mm']:>28.2f} / {m['gap_max_mm']:<6.2f}")
    worst = max((r["field_vs_collision"]["max_mm"] for r in rows), default=0.0)
    print(f"{len(rows)} objects; worst field-vs-collision disagreement {worst:.3f} mm "
          f"(limit {LIMIT_MM} mm); over the limit: {over or 'none'}")
    write_json(args.json, {"limit_mm": LIMIT_MM, "rows": rows, "over_limit": over,
                           "provenance": provenance()})
    return 1 if over else 0


def add_parser(sub) -> None:
    p = sub.add_parser("geometry", help="optimiser distance field vs the simulator's collision "
                       "shape, per object (and collision shape vs visual mesh)")
    p.add_argument("objects", nargs="*", help="object ids (default: the listed set)")
    p.add_argument("--split", choices=["seen", "unseen", "novel"], default=None)
    p.add_argument("--set", choices=["library", "real", "all"], default="library")
    p.add_argument("--limit", type=int, default=0, help="only the first N listed objects")
    p.add_argument("--mesh", help="a user mesh file instead (needs --extent)")
    p.add_argument("--extent", type=float, help="largest extent in metres for --mesh")
    p.add_argument("--json", metavar="PATH")
    p.set_defaults(func=cmd_geometry)
