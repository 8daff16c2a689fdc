"""Fidelity of the whole pipeline (issue 14): accuracy per person and the state of every output
surface, under each setting the issue names.

Settings (``--settings``, any of):

* ``render``   the bundled people, ground-truth normals (``normals.source=render``), body prior;
* ``network``  the same with the shipped normal network (``normals.source=network``);
* ``noprior``  the bundled scans without their ``_body`` files (a ``meshes:`` folder of links
               made here) and no body fitted in their place (``body.missing=none``), ground-truth
               normals: every offset from the silhouette, the region contacts and the camera alone;
* ``side``     the bundled people (with their bodies) turned 90 degrees (``--yaw``) about the up
               axis before the front view (a ``meshes:`` folder of links with a ``dataset.json``
               ``{"yaw_deg": 90}``), ground-truth normals: the legs and an arm overlap the body,
               the space between them hidden from both maps. Scored in the same frame as the
               frontal runs (the scan's), so the tables compare directly.

For each setting the pipeline runs once (``python -m pipeline run``; every variant for
``render``, ``ours`` and ``linear`` for the others, unless ``--variants`` says; no previews or
pictures) into its own report folder;
the scores come from each sample's ``evaluate/metrics.json`` (the evaluation protocol, DESIGN
§4) and the surface checks from its ``interpolate.json`` and ``complete.json`` (pymeshlab's
self-intersecting faces, watertightness, components, genus), found through the evaluation's
``meta.json`` (the keys of its inputs), not by recomputing keys from the code.

    .venv/bin/python -m bench.fidelity [--settings render network noprior] [-j 2] [--cache DIR] [--dense]

``--dense`` also scores every vertex (``evaluate.dense``: exact distances, area-weighted; the
integral the protocol's 1000 samples estimate): ``ours`` and ``linear`` differ by less than
those samples' noise (a person's ``ours - linear`` changes sign with the seed), so the counts of
people ``ours`` beats ``linear`` on are given by both.

Prints per setting a table per person and a summary (mean / median per variant, how many
people ``ours`` beats ``linear`` on, the largest self-intersection count), and writes
``bench/results/fidelity.json`` (``--name``).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.common import print_table, write_results

ROOT = Path(__file__).resolve().parents[1]
METRICS = ("chamfer_cm", "p2s_cm", "normal")
DENSE = ("chamfer_dense_cm", "p2s_dense_cm")   # with --dense (evaluate.dense): every-vertex means, no sampling noise
SETTINGS = {
    "render": {"dataset": "synthetic", "set": ["normals.source=render"], "variants": "ours,linear,direct,poisson"},
    "network": {"dataset": "synthetic", "set": ["normals.source=network"], "variants": "ours,linear"},
    # body.missing=none: no body fitted by the body stage (issue 16) in place of the missing files
    "noprior": {"dataset": None, "set": ["normals.source=render", "body.missing=none"], "variants": "ours,linear"},
    "side": {"dataset": None, "set": ["normals.source=render"], "variants": "ours,linear,poisson"},
}


BUNDLED = ROOT / "data" / "synthetic" / "meshes"


def scans_turned(folder: Path, yaw_deg: float, src: Path = BUNDLED) -> Path:
    """A folder of links to the scans of ``src`` (default the bundled ones) and their bodies, with
    a ``dataset.json`` that turns every person by ``yaw_deg`` about the up axis before the front
    view (data/adapters.py)."""
    folder.mkdir(parents=True, exist_ok=True)
    for p in sorted(src.glob("*.ply")):
        if not (folder / p.name).exists():
            os.symlink(p.resolve(), folder / p.name)
    (folder / "dataset.json").write_text(json.dumps({"yaw_deg": float(yaw_deg)}))
    return folder


def scans_without_prior(folder: Path, src: Path = BUNDLED) -> Path:
    """A folder of links to the scans of ``src`` (default the bundled ones), their ``_body``
    priors left out."""
    folder.mkdir(parents=True, exist_ok=True)
    for p in sorted(src.glob("*.ply")):
        if not p.stem.endswith("_body") and not (folder / p.name).exists():
            os.symlink(p.resolve(), folder / p.name)
    return folder


def pipeline_args(dataset: str, sets: list[str], variants: str, jobs: int, cache: str | None,
                  only: list[str] | None = None) -> list[str]:
    args = [dataset, "--set", f"complete.variants={variants}", "--set", f"evaluate.variants={variants}",
            "--set", "complete.preview=false", "--set", "evaluate.pictures=false"]
    for s in sets:
        args += ["--set", s]
    if cache:
        args += ["--cache", cache]
    if only:
        args += ["--only", *only]
    return args


def listed_samples(stdout: str) -> dict[str, str]:
    """``{sample: artifact folder}`` from ``pipeline run``'s closing listing (``  NAME<TAB>PATH``
    lines after ``outputs (...)``; the folder of the last stage, here ``evaluate``)."""
    if "\noutputs (" not in "\n" + stdout:
        return {}
    listed = ("\n" + stdout).split("\noutputs (", 1)[1].splitlines()[1:]
    pairs = [ln.strip().split("\t", 1) for ln in listed if ln.startswith("  ") and "\t" in ln]
    return {name: path.strip() for name, path in pairs}


def upstream_dirs(evaluate_dir: Path) -> dict[str, Path]:
    """The artifact folder of every stage an evaluation read, from its ``meta.json`` (the input
    keys it was built from), so that the files are found even if the code changed since."""
    meta = json.loads((evaluate_dir / "meta.json").read_text())
    cache = evaluate_dir.parent.parent
    return {st: cache / st / key for st, key in meta["key_parts"]["inputs"].items()}


def run_setting(dataset: str, sets: list[str], variants: str, jobs: int, reports: Path,
                cache: str | None, only: list[str] | None = None) -> tuple[dict, dict, float]:
    """One pipeline run; -> ({variant: {sample: metrics}}, {sample: surface checks}, seconds)."""
    base = pipeline_args(dataset, sets, variants, jobs, cache, only)
    cmd = [sys.executable, "-m", "pipeline", "run", *base, "-j", str(jobs), "--reports", str(reports)]
    t = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    seconds = time.perf_counter() - t
    if proc.returncode != 0:
        raise SystemExit(f"pipeline run failed (exit {proc.returncode}):\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    listed = listed_samples(proc.stdout)
    if not listed:
        raise SystemExit(f"no samples listed by the pipeline run:\n{proc.stdout[-2000:]}")
    scores, surfaces = read_samples(listed)
    return scores, surfaces, seconds


def read_samples(listed: dict[str, str]) -> tuple[dict, dict]:
    """Scores (each ``evaluate/metrics.json``) and surface checks (``interpolate.json``,
    ``complete.json``, ``stitch.json`` of the same run) of the listed samples."""
    scores: dict = {}
    surfaces = {}
    for sample, folder in listed.items():
        ev = Path(folder)
        if not (ev / "metrics.json").is_file():
            raise SystemExit(f"{sample}: no metrics.json in {ev}")
        for v, e in json.loads((ev / "metrics.json").read_text())["variants"].items():
            scores.setdefault(v, {})[sample] = {m: float(e[m]) for m in METRICS + DENSE if m in e}
        dirs = upstream_dirs(ev)
        entry = {}
        if (dirs.get("interpolate", ev) / "interpolate.json").is_file():
            js = json.loads((dirs["interpolate"] / "interpolate.json").read_text())
            entry["interpolated"] = dict(js.get("surface", {}), rows_max=js.get("rows"),
                                         rows_capped=js.get("rows_capped"), handles=js.get("handles"),
                                         strip_fraction=js.get("interpolated_vertices", 0) / max(js.get("vertices", 1), 1))
        if (dirs.get("complete", ev) / "complete.json").is_file():
            js = json.loads((dirs["complete"] / "complete.json").read_text())
            for v, e in js.get("variants", {}).items():
                entry[v] = dict(e.get("surface", {}), reset=e.get("reset"))
        if (dirs.get("stitch", ev) / "stitch.json").is_file():
            js = json.loads((dirs["stitch"] / "stitch.json").read_text())
            a = js.get("anchor", {})
            entry["stitch"] = {"rule": a.get("rule"), "regions_front": a.get("regions_front"),
                               "regions_back": a.get("regions_back"), "prior": a.get("prior")}
        surfaces[sample] = entry
    return scores, surfaces


def summarise(setting: str, scores: dict, surfaces: dict) -> list[dict]:
    rec = []
    samples = sorted(next(iter(scores.values())))
    for v, per in scores.items():
        r = {"case": setting, "method": v, "samples": len(per)}
        for m in METRICS + DENSE:
            vals = np.array([per[s][m] for s in samples if s in per and m in per[s]])
            if len(vals):
                r[f"{m}_mean"], r[f"{m}_median"] = float(vals.mean()), float(np.median(vals))
        si = [(surfaces[s].get(v) or {}).get("self_intersecting_faces") for s in samples]
        si = [x for x in si if x is not None]
        r["self_intersections_max"] = max(si) if si else None
        if v == "ours" and "linear" in scores:
            for m in ("chamfer_cm", "p2s_cm") + DENSE:
                if all(m in per[s] and m in scores["linear"][s] for s in samples):
                    r[f"beats_linear_{m}"] = int(sum(per[s][m] < scores["linear"][s][m] for s in samples))
        r["per_sample"] = {s: dict(per[s], **{"surface": surfaces[s].get(v)}) for s in samples}
        rec.append(r)
    return rec


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--settings", nargs="+", default=["render", "side", "network", "noprior"], choices=sorted(SETTINGS))
    ap.add_argument("--variants", default=None, help="comma-separated; default: per setting")
    ap.add_argument("-j", "--jobs", type=int, default=2)
    ap.add_argument("--cache", default=None, help="cache folder (default: the pipeline's)")
    ap.add_argument("--set", action="append", default=[], help="extra STAGE.KEY=VALUE for every setting")
    ap.add_argument("--name", default="fidelity")
    ap.add_argument("--dense", action="store_true",
                    help="also score every vertex (evaluate.dense: exact distances, area-weighted; no sampling noise)")
    ap.add_argument("--yaw", type=float, default=90.0, help="turn of the side setting, degrees")
    ap.add_argument("--only", nargs="+", default=None, help="only these people (while developing)")
    ap.add_argument("--scans", type=Path, default=BUNDLED,
                    help="scans (NAME.ply + NAME_body.ply) of the noprior and side settings (default: the "
                         "bundled people; e.g. held-out people of data.synthetic.generate --out DIR: DIR/meshes)")
    args = ap.parse_args()
    records, per_person = [], []
    with tempfile.TemporaryDirectory(prefix="fidelity_") as tmp:
        for setting in args.settings:
            spec = SETTINGS[setting]
            if spec["dataset"]:
                dataset = spec["dataset"]
            elif setting == "side":
                dataset = f"meshes:{scans_turned(Path(tmp) / 'side', args.yaw, args.scans)}"
            else:
                dataset = f"meshes:{scans_without_prior(Path(tmp) / 'scans', args.scans)}"
            variants = args.variants or spec["variants"]
            extra = ["evaluate.dense=true"] if args.dense else []
            scores, surfaces, seconds = run_setting(dataset, spec["set"] + args.set + extra, variants, args.jobs,
                                                    Path(tmp) / f"reports_{setting}", args.cache, args.only)
            print(f"{setting}: {seconds:.0f} s", flush=True)
            rows = summarise(setting, scores, surfaces)
            for r in rows:
                r["seconds"] = seconds
            records += rows
            for s in sorted(surfaces):
                row = {"case": setting, "sample": s}
                for v in scores:
                    row.update({f"{v}_{m}": scores[v][s][m] for m in METRICS + DENSE if m in scores[v][s]})
                for v in ("interpolated", *scores):
                    row[f"{v}_si"] = (surfaces[s].get(v) or {}).get("self_intersecting_faces")
                row["strip"] = (surfaces[s].get("interpolated") or {}).get("strip_fraction")
                row["genus"] = (surfaces[s].get("interpolated") or {}).get("genus")
                per_person.append(row)
            # tables and JSON after every setting, so that a long run that is cut off keeps its results
            report(records, per_person, args, final=setting == args.settings[-1])


def report(records: list[dict], per_person: list[dict], args, final: bool) -> None:
    """Print the tables of the settings run so far and write ``bench/results/<name>.json``."""
    done = sorted({r["case"] for r in records}, key=args.settings.index)
    variants = sorted({r["method"] for r in records}, key=["ours", "linear", "direct", "poisson"].index)
    dense = [m for m in DENSE if any(f"ours_{m}" in r for r in per_person)]
    cols = ["case", "sample"] + [f"{v}_{m}" for v in variants for m in METRICS + tuple(dense)] + \
           ["interpolated_si"] + [f"{v}_si" for v in variants] + ["strip", "genus"]
    if final:
        print_table(per_person, cols, title="per person (cm, cm, normal error; self-intersecting faces)")
    else:
        print_table([r for r in per_person if r["case"] == done[-1]], [c for c in cols if c in per_person[-1]],
                    title=f"per person, {done[-1]} (cm, cm, normal error; self-intersecting faces)")
    print_table(records, ["case", "method", "chamfer_cm_mean", "chamfer_cm_median", "p2s_cm_mean", "p2s_cm_median",
                          "normal_mean", "normal_median", "beats_linear_chamfer_cm", "beats_linear_p2s_cm"]
                + [c for m in dense for c in (f"{m}_mean", f"beats_linear_{m}")]
                + ["self_intersections_max", "seconds"], title=f"summary ({', '.join(done)})")
    views = frontal_and_side(per_person)
    if views:
        print_table(views, ["sample", "view"] + [c for c in views[0] if c not in ("sample", "view")],
                    title="frontal (render) and side (yaw) views, ground-truth normals: Chamfer cm")
    write_results(args.name, records, extra={"per_person": per_person, "settings": args.settings,
                                            "settings_done": done, "variants": variants, "set": args.set,
                                            "yaw_deg": args.yaw, "only": args.only, "views": views})


def frontal_and_side(per_person: list[dict]) -> list[dict]:
    """Per person (and their mean) the Chamfer of each variant seen from the front (``render``)
    and from the side (``side``), one row per view, where both settings ran."""
    by = {(r["case"], r["sample"]): r for r in per_person}
    people = sorted({s for c, s in by if c == "side"} & {s for c, s in by if c == "render"})
    if not people:
        return []
    variants = [v for v in ("ours", "linear", "direct", "poisson")
                if all(f"{v}_chamfer_cm" in by[("side", s)] and f"{v}_chamfer_cm" in by[("render", s)]
                       for s in people)]
    rows = []
    for view, case in (("front", "render"), ("side", "side")):
        for s in people:
            rows.append({"sample": s, "view": view, **{v: by[(case, s)][f"{v}_chamfer_cm"] for v in variants},
                         "genus": by[(case, s)].get("genus")})
        rows.append({"sample": "mean", "view": view,
                     **{v: float(np.mean([by[(case, s)][f"{v}_chamfer_cm"] for s in people])) for v in variants},
                     "genus": None})
    return rows


if __name__ == "__main__":
    main()
