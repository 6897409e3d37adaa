"""Table 1: the object's model from one RGB-D frame (shaping.controller.reconstruction).

Rendered views with known answers (shaping.sim.synthetic_view: the surface
rigid, both green grippers where they hold it, the table behind, D435-like
depth noise and dropout): rods of radius 3-40 mm and length 0.3-0.8 m,
straight, bent in the image plane and bent out of it, each placed with a
random yaw (seeded) as a real placement is; the straight rods also exactly
along the pixel rows (the worst case of a hard-edged render, reported on
its own rows); and blocks (sponge, thin and thick convoluted foam) of
several sizes. Then the paper's FEM alignment of each rod's gmsh cylinder
to its observed centreline (k_s rigid particles), timed with the mesh
generation. Then the closed loop with the model from the camera against the
catalogue model on the noodle and sponge tasks of diagrams/shaping.yaml.

    python benchmarks/reconstruction.py            # everything (~5 min)
    python benchmarks/reconstruction.py --no-loop  # the views only

Prints the table and writes benchmarks/results/reconstruction.json.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

from provenance import provenance

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from pydrake.math import RigidTransform, RollPitchYaw  # noqa: E402

from shaping.cell import objects  # noqa: E402
from shaping.cell.config import GraspConfig, Scenario  # noqa: E402
from shaping.cell.grasp import compute_grasp  # noqa: E402
from shaping.sim.camera import DepthNoiseParams  # noqa: E402
from shaping.controller.reconstruction import ReconstructionError, align_rod, reconstruct  # noqa: E402
from shaping.sim.synthetic_view import arc_centreline, grasps_on_curve, render, tube_surface  # noqa: E402

CENTRE = np.array([0.6, 0.0, 0.35])
VIEW_DIR = np.array([0.55, 0.0, 0.60]) / np.linalg.norm([0.55, 0.0, 0.60])  # from the object to the camera
IN_PLANE = np.array([-0.60, 0.0, 0.55]) / np.linalg.norm([-0.60, 0.0, 0.55])  # image "up" at the object
GRASP_DEPTH = 0.03


def scenario_for(extent: float) -> Scenario:
    """The default camera, moved back along its view line so an object of
    this extent (and its grippers) fits in the image."""
    s = Scenario()
    dist = 0.81 * max(1.0, (extent + 0.35) / 0.8)
    s.camera.position = (CENTRE + dist * VIEW_DIR).tolist()
    s.camera.look_at = CENTRE.tolist()
    return s


BLURS_PX = (0.0, 1.0)


def rod_cases(rng):
    cases = []
    for radius in (0.003, 0.005, 0.01, 0.02, 0.03, 0.04):
        for length in (0.3, 0.5, 0.8):
            if length < 10 * radius:
                continue
            for bend, towards in (("straight", None), ("in_plane", IN_PLANE), ("out_of_plane", VIEW_DIR)):
                cases.append(dict(radius=radius, length=length, bend=bend, towards=towards,
                                  bend_deg=0.0 if towards is None else float(rng.uniform(40, 90)),
                                  yaw_deg=float(rng.uniform(-10, 10)), aligned=False))
            cases.append(dict(radius=radius, length=length, bend="straight", towards=None, bend_deg=0.0,
                              yaw_deg=0.0, aligned=True))
    return cases


def run_rod(case, seed, blur_px=0.0):
    R = RollPitchYaw(0, 0, np.radians(case["yaw_deg"])).ToRotationMatrix().matrix()
    axis = R @ np.array([0.0, 1.0, 0.0])
    towards = R @ (case["towards"] if case["towards"] is not None else np.array([1.0, 0.0, 0.0]))
    c = arc_centreline(case["length"], case["bend_deg"], CENTRE, axis_W=axis, bend_towards=towards)
    x0 = R @ np.array([1.0, 0.0, 0.0])
    v, t = tube_surface(c, case["radius"], x0=x0)
    X_WG = grasps_on_curve(c, GRASP_DEPTH, x0=x0)
    kind = "rope" if case["radius"] <= 0.005 else "foam_noodle"
    view = render(v, t, objects.default_color(kind), X_WG, scenario_for(float(np.ptp(c, axis=0).max())),
                  noise=DepthNoiseParams(0.0026, 0.02, seed), blur_px=blur_px)
    row = dict(case, towards=None, kind=kind, blur_px=blur_px)
    try:
        rec = reconstruct(view.rgb, view.depth, view.info, view.X_WC, view.X_WG, GRASP_DEPTH)
    except ReconstructionError as e:
        row.update(error=str(e))
        return row
    row.update(found=rec.kind, radius_m=rec.radius, length_m=rec.length, width_variation=rec.width_variation,
               radius_error=rec.radius / case["radius"] - 1.0,
               radius_error_distance_transform=(rec.radius_distance_transform / case["radius"] - 1.0
                                                if rec.radius_distance_transform else None),
               length_error=rec.length / case["length"] - 1.0,
               seconds=rec.seconds)
    if rec.kind == "rod":
        t0 = time.perf_counter()
        mesh = objects.make_object_mesh(kind, {"radius": rec.radius, "length": rec.length}, target_nodes=135)
        t1 = time.perf_counter()
        _, rms, converged = align_rod(mesh, rec)
        row.update(mesh_s=t1 - t0, align_s=time.perf_counter() - t1, align_rms_m=rms, align_converged=converged,
                   total_s=rec.seconds + time.perf_counter() - t0)
    return row


def block_cases(rng):
    out = []
    for kind, sizes in (("sponge", [{}, dict(length=0.2, width=0.08, thickness=0.04),
                                    dict(length=0.4, width=0.12, thickness=0.06),
                                    dict(length=0.3, width=0.05, thickness=0.05)]),
                        ("thin_convoluted_foam", [{}, dict(length=0.3, width=0.12, thickness=0.03)]),
                        ("convoluted_foam", [{}, dict(length=0.35, width=0.16, thickness=0.05)])):
        for size in sizes:
            out.append(dict(kind=kind, size=size, yaw_deg=float(rng.uniform(-10, 10))))
    return out


def run_block(case, seed):
    kind = case["kind"]
    s = objects.resolve_size(kind, case["size"])
    mesh = objects.make_object_mesh(kind, case["size"], target_nodes=300)
    X_WO = RigidTransform(RollPitchYaw(0, 0, np.radians(case["yaw_deg"])), CENTRE)
    g = compute_grasp(mesh, X_WO, GraspConfig(depth=GRASP_DEPTH))
    v = mesh.visual_nodes @ X_WO.rotation().matrix().T + X_WO.translation()
    view = render(v, mesh.visual_tris, objects.default_color(kind), g.X_WG, scenario_for(s["length"]),
                  noise=DepthNoiseParams(0.0026, 0.02, seed))
    wave = (s["wave_amplitude"], s["wave_length"]) if "wave_amplitude" in s else None
    row = dict(kind=kind, true_size_m=[s["width"], s["length"], s["thickness"]], yaw_deg=case["yaw_deg"])
    try:
        rec = reconstruct(view.rgb, view.depth, view.info, view.X_WC, view.X_WG, GRASP_DEPTH, wave=wave)
    except ReconstructionError as e:
        row.update(error=str(e))
        return row
    row.update(found=rec.kind, seconds=rec.seconds)
    if rec.kind == "block":
        est = np.array([rec.width, rec.length, rec.thickness])
        row.update(size_m=est.tolist(), size_error=(est / np.array(row["true_size_m"]) - 1.0).tolist())
    return row


def closed_loop():
    from shaping.closed_loop import run_shaping
    from shaping.cell.loading import load_scenario

    import yaml

    path = HERE.parent / "diagrams" / "shaping.yaml"
    tasks = [k for k, v in yaml.safe_load(path.read_text()).items()
             if isinstance(v, dict) and v.get("object", {}).get("kind") in ("sponge", "foam_noodle")]
    rows = []
    for name in tasks:
        for from_camera in (False, True):
            sc = load_scenario(HERE.parent / "diagrams" / "shaping.yaml", name,
                               "{model_mesh: {from_camera: true}}" if from_camera else "{}")
            r = run_shaping(sc, name)
            rows.append(dict(task=name, model="camera" if from_camera else "catalogue", success=r["success"],
                             true_success=r["true_success"], final_true_error_m=r["final_true_error_m"],
                             iterations=r["iterations"], reconstruction=r["reconstruction"]))
            print(f"  {name:28s} {rows[-1]['model']:9s} success {r['success']!s:5s} true e "
                  f"{r['final_true_error_m']:.4f} m, {r['iterations']} iterations", flush=True)
    return rows


def _stats(values):
    a = np.abs(np.asarray([v for v in values if v is not None], float))
    return {"mean": float(a.mean()) if a.size else None, "worst": float(a.max()) if a.size else None, "n": int(a.size)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--no-loop", action="store_true")
    ap.add_argument("--out", default=str(HERE / "results" / "reconstruction.json"))
    args = ap.parse_args()
    rng = np.random.default_rng(11)
    # each rod twice: the render's hard edges, and a lens blur of 1 px (shaping.sim.synthetic_view)
    rods = [run_rod(c, 100 + i, blur) for i, c in enumerate(rod_cases(rng)) for blur in BLURS_PX]
    blocks = [run_block(c, 500 + i) for i, c in enumerate(block_cases(rng))]
    print(f"{'rod':>6s} {'r mm':>6s} {'L m':>5s} {'bend':>12s} {'yaw':>5s} {'blur':>4s} {'r err':>7s} {'L err':>7s} "
          f"{'align mm':>8s} {'total s':>7s}")
    for r in rods:
        if "error" in r or r.get("found") != "rod":
            print(f"{r['kind'][:6]:>6s} {1e3 * r['radius']:6.1f} {r['length']:5.2f} {r['bend']:>12s} "
                  f"{r['yaw_deg']:5.1f} {r['blur_px']:4.1f}  FAILED: {r.get('error') or 'seen as ' + r['found']}")
            continue
        print(f"{r['kind'][:6]:>6s} {1e3 * r['radius']:6.1f} {r['length']:5.2f} {r['bend']:>12s} {r['yaw_deg']:5.1f} "
              f"{r['blur_px']:4.1f} {100 * r['radius_error']:+6.1f}% {100 * r['length_error']:+6.1f}% {1e3 * r['align_rms_m']:8.2f} "
              f"{r['total_s']:7.2f}")
    print(f"{'block':>22s} {'true size (m)':>22s} {'errors w / L / t':>24s}")
    for b in blocks:
        if "size_error" not in b:
            print(f"{b['kind']:>22s} FAILED: {b.get('error') or 'seen as ' + b['found']}")
            continue
        print(f"{b['kind']:>22s} {str(np.round(b['true_size_m'], 3).tolist()):>22s} "
              + " ".join(f"{100 * e:+6.1f}%" for e in b["size_error"]))
    general = [r for r in rods if not r["aligned"] and r["blur_px"] == 0.0]
    aligned = [r for r in rods if r["aligned"] and r["blur_px"] == 0.0]
    blurred = [r for r in rods if not r["aligned"] and r["blur_px"] > 0.0]
    blurred_aligned = [r for r in rods if r["aligned"] and r["blur_px"] > 0.0]
    summary = {
        "rods_failed": sum(1 for r in rods if r.get("found") != "rod"),
        "blocks_failed": sum(1 for b in blocks if "size_error" not in b),
        "radius_error": _stats(r.get("radius_error") for r in general),
        "length_error": _stats(r.get("length_error") for r in general),
        "radius_error_distance_transform": _stats(r.get("radius_error_distance_transform") for r in general),
        "radius_error_grid_aligned": _stats(r.get("radius_error") for r in aligned),
        "radius_error_blurred": _stats(r.get("radius_error") for r in blurred),
        "length_error_blurred": _stats(r.get("length_error") for r in blurred),
        "radius_error_blurred_grid_aligned": _stats(r.get("radius_error") for r in blurred_aligned),
        "length_error_grid_aligned": _stats(r.get("length_error") for r in aligned),
        "block_size_error": _stats(e for b in blocks for e in b.get("size_error", [])),
        "alignments_not_converged": sum(1 for r in rods if r.get("align_converged") is False),
        "seconds_reconstruct_median": float(np.median([r["seconds"] for r in rods + blocks if "seconds" in r])),
        "seconds_with_mesh_and_alignment_median": float(np.median([r["total_s"] for r in rods if "total_s" in r])),
        "seconds_with_mesh_and_alignment_max": float(np.max([r["total_s"] for r in rods if "total_s" in r])),
    }
    print(json.dumps(summary, indent=1))
    for label, key in (("random yaw", "radius_error"), ("random yaw, 1 px lens blur", "radius_error_blurred"),
                       ("along the pixel rows", "radius_error_grid_aligned"),
                       ("along the pixel rows, 1 px lens blur", "radius_error_blurred_grid_aligned")):
        st = summary[key]
        print(f"radius, {label:38s} mean |err| {100 * st['mean']:5.1f}%  worst {100 * st['worst']:5.1f}%  (n={st['n']})")
    loop = [] if args.no_loop else closed_loop()
    out = {**provenance(), "summary": summary, "rods": rods, "blocks": blocks,
           "closed_loop": loop}
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(out, indent=1, default=float))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
