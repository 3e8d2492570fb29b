"""``rbpose object list|import|show``: the object registry (YCB objects and user meshes).

``rbpose object import MESH --name NAME --units mm`` stores an OBJ (+MTL + texture), PLY (vertex colours),
GLB/GLTF, STL or OFF mesh under ``<assets>/objects/NAME/``. Poses of imported objects are reported in the
mesh file's own frame (the mesh is never re-centred).
"""

from __future__ import annotations

import argparse
import json

from rbpose.scene.objects import SYMMETRIES, UNIT_SCALE, get_object, import_object, list_objects


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="action", required=True)
    p_list = sub.add_parser("list", help="list known objects")
    p_list.add_argument("--json", action="store_true", help="one JSON object per line")
    p_show = sub.add_parser("show", help="print one object's description as JSON")
    p_show.add_argument("object", help="name or BOP id")
    p_imp = sub.add_parser("import", help="import a user mesh")
    p_imp.add_argument("mesh", help="mesh file: .obj (+.mtl/texture), .ply, .glb, .gltf, .stl, .off")
    p_imp.add_argument("--name", required=True, help="object name (letters, digits, _ - .)")
    p_imp.add_argument("--units", required=True, choices=sorted(UNIT_SCALE, key=UNIT_SCALE.get),
                       help="length unit of the file's coordinates")
    p_imp.add_argument("--symmetry", default="none", choices=SYMMETRIES)
    p_imp.add_argument("--symmetry-axis", type=float, nargs=3, default=None, metavar=("X", "Y", "Z"),
                       help="axis of a continuous symmetry, mesh frame")
    p_imp.add_argument("--bop-id", type=int, default=None, help="BOP object id (default: next free >= 100)")
    p_imp.add_argument("--overwrite", action="store_true", help="replace an existing object of that name")
    for p in (p_list, p_show, p_imp):
        p.add_argument("--assets", default=None,
                       help="assets folder (default: $RBPOSE_ASSETS, <checkout>/assets or ~/.cache/rbpose/assets)")


def run(args: argparse.Namespace) -> int:
    if args.action == "list":
        for info in list_objects(args.assets):
            if args.json:
                print(json.dumps(info.to_json()))
            else:
                present = "ok" if info.mesh_path.exists() else "missing (rbpose assets fetch)"
                print(f"{info.bop_id!s:>4}  {info.name:<28} {info.diameter_m * 1000:7.1f} mm  "
                      f"{info.symmetry:<10} {info.source:<5} {present}")
        return 0
    if args.action == "show":
        # a string: "006" is a name prefix, "15" a BOP id (see get_object)
        print(json.dumps(get_object(args.object, args.assets).to_json(), indent=1))
        return 0
    info = import_object(
        args.mesh, args.name, units=args.units, root=args.assets, symmetry=args.symmetry,
        symmetry_axis=None if args.symmetry_axis is None else tuple(args.symmetry_axis),
        bop_id=args.bop_id, overwrite=args.overwrite,
    )
    print(json.dumps(info.to_json(), indent=1))
    return 0
