"""Benchmark of the renderer: a ~100k-face bumpy sphere, front + back maps at 512².

Methods: ``two-cast`` (:class:`stages.common.render.Renderer`, one forward and one reversed
first-hit cast per pixel; BVH build timed separately), with Embree called by the compiled
caller (``engine=direct``) and through embreex (``engine=embreex``), and ``normal image`` (the
evaluation's front normals only, direct), against the baseline ``multi-hit``
(:func:`stages.common.render.render_reference`, every hit along every ray). Accuracy: pixels
whose mask differs and the largest depth difference between the two.

Run: ``.venv/bin/python -m bench.render``
"""
from __future__ import annotations

import os

import numpy as np

from bench.common import Timer, print_table, write_results
from pipeline.camera import Camera


def bumpy_sphere(count: int = 160, amplitude: float = 0.03) -> tuple[np.ndarray, np.ndarray]:
    """Watertight UV sphere (count 160: 101 120 faces) with radial bumps, radius ~1."""
    import trimesh

    m = trimesh.creation.uv_sphere(radius=1.0, count=[count, count])
    V = np.asarray(m.vertices)
    r = 1.0 + amplitude * np.sin(7 * V[:, 0]) * np.sin(5 * V[:, 1]) * np.sin(6 * V[:, 2])
    return V * r[:, None], np.asarray(m.faces)


def main() -> None:
    import trimesh

    from stages.common.render import Renderer, render_reference

    # 101k faces; and the same with an inner, inward-facing shell (202k faces, four hits per ray)
    V, F = bumpy_sphere(160)
    m = trimesh.Trimesh(V, F, process=False)
    inner = trimesh.Trimesh(V * 0.7, F[:, ::-1], process=False)  # inner shell, inward-facing
    both = trimesh.util.concatenate([m, inner])
    cases = {"bumpy-sphere-101k": (V, F), "two-shells-202k": (np.asarray(both.vertices), np.asarray(both.faces))}
    records = []
    for case, (Vc, Fc) in cases.items():
        for proj in ("orthographic", "perspective"):
            if proj == "orthographic":
                cam = Camera(512, 512, pixel_size=2.2 / 512)
            else:
                T = np.eye(4)
                T[2, 3] = -4.0
                cam = Camera(512, 512, projection="perspective", K=((900.0, 0, 255.5), (0, 900.0, 255.5), (0, 0, 1)),
                             world_to_camera=tuple(map(tuple, T.tolist())))
            runs = {}
            for engine in ("direct", "embreex"):
                with Timer() as tb:
                    rend = Renderer(Vc, Fc, engine=engine)
                    rend.render(cam)  # the first cast commits embreex's scene: part of the build
                times, ntimes = [], []
                for _ in range(5):
                    with Timer() as t:
                        r = rend.render(cam)
                    times.append(t.seconds)
                    with Timer() as t:
                        rend.normal_image(cam)
                    ntimes.append(t.seconds)
                runs[engine] = (r, min(times), min(ntimes), tb.seconds)
            with Timer() as tr:
                ref = render_reference(Vc, Fc, cam)
            base = dict(case=case, projection=proj, faces=len(Fc), resolution="512x512")
            for engine, (r, sec, nsec, bsec) in runs.items():
                both_m = r.mask & ref.mask
                dd = max(float(np.abs(r.depth_front - ref.depth_front)[both_m].max()),
                         float(np.abs(r.depth_back - ref.depth_back)[both_m].max()))
                acc = dict(pixels=int(r.mask.sum()), mask_mismatch_px=int((r.mask != ref.mask).sum()), max_depth_diff=dd)
                records.append(dict(base, method=f"two-cast ({engine})", seconds=sec, build_seconds=bsec, **acc))
                records.append(dict(base, method=f"normal image ({engine})", seconds=nsec, build_seconds=bsec, **acc))
            same = all(np.array_equal(getattr(runs["direct"][0], f), getattr(runs["embreex"][0], f), equal_nan=True)
                       for f in ("mask", "face_front", "face_back", "depth_front", "depth_back"))
            print(f"{case} {proj}: direct and embreex maps identical: {same}", flush=True)
            records.append(dict(base, method="multi-hit (baseline)", seconds=tr.seconds, build_seconds=None,
                                mask_mismatch_px=0, max_depth_diff=0.0))
    print_table(records, ["case", "projection", "faces", "method", "seconds", "build_seconds", "pixels",
                          "mask_mismatch_px", "max_depth_diff"],
                title="render: front + back maps at 512x512 (seconds = best of 5 for two-cast)")
    load = os.getloadavg()
    print(f"load average during the run: {load[0]:.1f} (1 min), on {os.cpu_count()} cores")
    write_results("render", records, extra={"loadavg_1_5_15": list(load)})


if __name__ == "__main__":
    main()
