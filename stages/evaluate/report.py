"""The per-dataset report: tables, a bar plot, pictures and an ``index.html`` that shows them.

``build_report(dataset, entries, out_dir)`` reads the ``metrics.json`` of every evaluated
sample (``entry["dirs"]["evaluate"]``) and writes into ``out_dir``::

    summary.csv      one row per (sample, variant): chamfer_cm, p2s_cm, s2p_cm, normal, and the
                     normals the row rests on (source, checkpoint sha256)
    summary.md       mean and median per variant, shaped like the paper's Table 1
                     (rows Chamfer / P2S / Normal, columns the variants), and the stage times
    metrics.json     flat {"<variant>_<metric>_<mean|median>": value, ...} for `dvc metrics show`,
                     with ``normals_source`` / ``normals_label``, and the same keys prefixed by
                     each normals source the report holds (``render_ours_chamfer_cm_mean``)
    sources.json     one summary per normals source (``network``: from the image, ``render``:
                     ground-truth normals, the upper bound); the CLI carries the summaries of
                     the other sources over from the previous report of the dataset, so when
                     both runs exist the report shows their tables side by side
    bars.png         per-sample bars of every metric, one colour per variant
    samples/<name>/  views.png and error.png of each sample (copied), and
                     mesh-<key>-<variant>.png: the reconstruction itself (``ours``, else the first
                     variant there is), front | side, ray-cast and shaded at report-build time
                     (:func:`mesh_views`) and reused by the next build while the complete
                     artifact's key is the same; without ground truth also image.png (the input),
                     overlay.png (the body stage's picture of the detected person and the body
                     fitted to it, when it fitted one) and normals.png (the front | back normal maps)
    index.html       all of the above on one page

A dataset without ground truth (``images:``) gets a page of its reconstructions: the caption
says so, and there is no table of numbers that could not be measured.

Warnings of the body stage (``body/body.json``: a person cut off by the frame, several people)
are listed with the evaluation's. An entry with an ``"error"`` (the CLI passes the failing
stage's message for a sample that did not reach evaluation: no person in the photo, a person
too small) is listed under "Failed" with that message.

A run with ``registration: icp`` says "ICP-registered" in every title and table caption.
"""
from __future__ import annotations

import csv
import html
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.io import read_json, write_json
from stages.common.provenance import UNKNOWN

METRICS = (("chamfer_cm", "Chamfer (cm)"), ("p2s_cm", "P2S (cm)"), ("normal", "Normal"))
SOURCE_TITLES = {"network": "From the image", "files": "From the given normal maps",
                 "render": "Ground-truth normals (upper bound)", "unknown": "Normals of unknown source"}
SOURCE_ORDER = ("network", "files", "render", "unknown")
VARIANT_ORDER = ("ours", "linear", "direct", "poisson")
PICTURES = ("views.png", "error.png")
MESH_TILE = 256   # pixels of each of the two renders of the reconstruction
INPUTS = (("prepare", "image.png", "image.png", "input image"),
          ("body", "overlay.png", "overlay.png", "person found and body fitted (outline, body, keypoints)"),
          ("normals", "preview.png", "normals.png", "normal maps, front | back"))


def _load(entries: list[dict]) -> tuple[list[dict], list[str]]:
    """(metrics of the evaluated samples, names of the samples without metrics)."""
    rows, missing = [], []
    for e in entries:
        d = e.get("dirs", {}).get("evaluate")
        path = Path(d) / "metrics.json" if d is not None else None
        if path is None or not path.is_file():
            missing.append(str(e["sample"]))
            continue
        m = read_json(path)
        m["_dir"] = Path(d)
        m["_entry"] = e
        rows.append(m)
    return rows, missing


def _variants(rows: list[dict]) -> list[str]:
    seen: list[str] = []
    for m in rows:
        for v in m.get("variants", {}):
            if v not in seen:
                seen.append(v)
    return sorted(seen, key=lambda v: (VARIANT_ORDER.index(v) if v in VARIANT_ORDER else 99, v))


def _registration(rows: list[dict]) -> str:
    regs = {m.get("protocol", {}).get("registration", "none") for m in rows if m.get("variants")}
    return regs.pop() if len(regs) == 1 else ("mixed" if regs else "none")


def _stats(rows: list[dict], variants: list[str]) -> dict[str, dict[str, dict[str, float]]]:
    """{variant: {metric: {"mean", "median", "n"}}} over the samples that have the variant."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    for v in variants:
        out[v] = {}
        for key, _ in METRICS:
            x = np.array([float(m["variants"][v][key]) for m in rows if v in m.get("variants", {})
                          and m["variants"][v].get(key) is not None], float)
            x = x[np.isfinite(x)]
            out[v][key] = {"mean": float(x.mean()) if len(x) else float("nan"),
                           "median": float(np.median(x)) if len(x) else float("nan"), "n": int(len(x))}
    return out


def _stage_times(rows: list[dict]) -> dict[str, dict[str, float]]:
    """Mean wall time and largest peak memory of every stage over the samples."""
    acc: dict[str, dict[str, list[float]]] = {}
    for m in rows:
        times = dict(m.get("stage_times", {}))
        meta = m["_dir"] / "meta.json"  # the evaluate stage's own, written by the runner
        if meta.is_file():
            mm = read_json(meta)
            if isinstance(mm, dict):
                times["evaluate"] = {k: float(mm[k]) for k in ("wall_s", "peak_mb") if isinstance(mm.get(k), (int, float))}
        for stage, t in times.items():
            a = acc.setdefault(stage, {"wall_s": [], "peak_mb": []})
            for k in ("wall_s", "peak_mb"):
                if k in t:
                    a[k].append(float(t[k]))
    return {s: {"wall_s_mean": float(np.mean(a["wall_s"])) if a["wall_s"] else float("nan"),
                "peak_mb_max": float(np.max(a["peak_mb"])) if a["peak_mb"] else float("nan"),
                "samples": len(a["wall_s"])} for s, a in acc.items()}


def _fmt(x: float, key: str) -> str:
    if not np.isfinite(x):
        return "-"
    return f"{x:.4f}" if key == "normal" else f"{x:.3f}"


def summary_table(stats: dict, variants: list[str]) -> list[list[str]]:
    """Table 1 shape with mean and median side by side: header row + one row per metric."""
    head = [""] + [f"{v} {s}" for v in variants for s in ("mean", "median")]
    body = [[label] + [_fmt(stats[v][key][s], key) for v in variants for s in ("mean", "median")]
            for key, label in METRICS]
    return [head] + body


def _markdown(table: list[list[str]]) -> str:
    lines = ["| " + " | ".join(table[0]) + " |", "|" + "|".join(["---"] + ["---:"] * (len(table[0]) - 1)) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in table[1:]]
    return "\n".join(lines)


def _bar_plot(path: Path, rows: list[dict], variants: list[str], title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = [m["sample"] for m in rows if m.get("variants")]
    n = max(1, len(names))
    width = min(40.0, max(6.0, 0.35 * n * max(1, len(variants)) + 2.0))
    fig, axes = plt.subplots(len(METRICS), 1, figsize=(width, 2.6 * len(METRICS)), squeeze=False)
    bw = 0.8 / max(1, len(variants))
    x = np.arange(len(names))
    for ax, (key, label) in zip(axes[:, 0], METRICS):
        for k, v in enumerate(variants):
            y = [float(m["variants"][v][key]) if v in m["variants"] else np.nan for m in rows if m.get("variants")]
            ax.bar(x + (k - (len(variants) - 1) / 2) * bw, y, bw, label=v)
        ax.set_ylabel(label)
        ax.set_xticks(x)
        ax.set_xticklabels(names, rotation=60 if n > 6 else 0, ha="right" if n > 6 else "center", fontsize=7)
        ax.grid(axis="y", alpha=0.3)
    axes[0, 0].legend(ncol=len(variants), fontsize=8, loc="upper right")
    axes[0, 0].set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _html_table(table: list[list[str]]) -> str:
    out = ["<table>", "<tr>" + "".join(f"<th>{html.escape(c)}</th>" for c in table[0]) + "</tr>"]
    out += ["<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in table[1:]]
    out.append("</table>")
    return "\n".join(out)


def normals_of(rows: list[dict]) -> dict:
    """The normals record shared by the rows (``metrics.json["normals"]``); mixed sources give
    ``{"source": "mixed", "label": "mixed: a, b"}``."""
    recs = {}
    for m in rows:
        n = m.get("normals") or UNKNOWN
        recs[(n.get("source"), n.get("checkpoint_sha256"))] = n
    if len(recs) == 1:
        return dict(next(iter(recs.values())))
    if not recs:
        return dict(UNKNOWN)
    return {"source": "mixed", "label": "mixed: " + ", ".join(sorted(str(n.get("label")) for n in recs.values()))}


def source_summary(rows: list[dict], variants: list[str], caption: str) -> dict:
    """What ``sources.json`` keeps of one normals source: label, caption, variants and statistics."""
    n = normals_of(rows)
    return {"source": n.get("source"), "label": n.get("label"), "checkpoint_sha256": n.get("checkpoint_sha256"),
            "samples": len(rows), "variants": variants, "caption": caption, "stats": _stats(rows, variants)}


def _title(summary: dict) -> str:
    return f"{SOURCE_TITLES.get(summary['source'], summary['source'])}: {summary['label']}"


def _ordered(summaries: list[dict]) -> list[dict]:
    return sorted(summaries, key=lambda d: SOURCE_ORDER.index(d["source"]) if d["source"] in SOURCE_ORDER else 9)


def _flat(stats: dict, variants: list[str]) -> dict[str, float]:
    return {f"{v}_{key}_{s}": stats[v][key][s] for v in variants for key, _ in METRICS for s in ("mean", "median")}


def mesh_views(V: np.ndarray, F: np.ndarray, tile: int = MESH_TILE) -> np.ndarray:
    """The reconstruction from the front and from the side, shaded, on white, side by side.

    Parameters
    ----------
    V : (n, 3) float
        Vertices in the camera frame (x right, y up, z towards the viewer), as
        ``complete/<variant>/complete.ply`` has them.
    F : (m, 3) int
    tile : int
        Side of each square render in pixels.

    Returns
    -------
    (tile, 2 * tile + 4, 3) uint8
        Front (the input camera's view) | side (turned 90 degrees about y).
    """
    from pipeline.camera import Camera
    from stages.common.render import Renderer, shade

    r = Renderer(V, F)
    lo, hi = r.V.min(axis=0), r.V.max(axis=0)
    tiles = []
    for yaw in (0.0, 90.0):
        res = r.render(Camera.look_from_front(tile, tile, lo, hi, yaw_deg=yaw, up="y", front="+z"))
        img = shade(res)
        img[~res.mask] = 255
        tiles.append(img)
    gap = np.full((tile, 4, 3), 220, np.uint8)
    return np.concatenate([tiles[0], gap, tiles[1]], axis=1)


def _mesh_source(dirs: dict) -> tuple[str, Path] | None:
    """(variant, complete.ply) of the reconstruction to show: ``ours``, else the first there is."""
    d = dirs.get("complete")
    if d is None:
        return None
    for v in VARIANT_ORDER + tuple(sorted(p.name for p in Path(d).iterdir() if p.is_dir())):
        if (Path(d) / v / "complete.ply").is_file():
            return v, Path(d) / v / "complete.ply"
    return None


def _mesh_picture(sample: str, dirs: dict, out_dir: Path, previous: Path | None) -> tuple[str, str, str]:
    """Write ``samples/<sample>/mesh-<key>-<variant>.png`` (from ``previous`` when it has it).

    Returns
    -------
    (relative path or "", variant or "", problem or "")
    """
    src = _mesh_source(dirs)
    if src is None:
        return "", "", "no reconstruction (complete/<variant>/complete.ply) to show"
    variant, ply = src
    rel = f"samples/{sample}/mesh-{ply.parent.parent.name[:16]}-{variant}.png"
    dst = out_dir / rel
    dst.parent.mkdir(parents=True, exist_ok=True)
    if previous is not None and (Path(previous) / rel).is_file():
        shutil.copyfile(Path(previous) / rel, dst)
        return rel, variant, ""
    from pipeline.errors import PipelineError
    from pipeline.io import read_ply, write_png

    try:
        m = read_ply(ply)
        write_png(dst, mesh_views(m.V, m.F))
    except (OSError, ValueError, PipelineError) as exc:
        return "", variant, f"{ply}: not drawn ({exc})"
    return rel, variant, ""


def body_warnings(dirs: dict) -> list[str]:
    """The ``warnings`` the body stage recorded in its ``body.json`` (none without the stage)."""
    p = Path(dirs["body"]) / "body.json" if "body" in dirs else None
    if p is None or not p.is_file():
        return []
    try:
        d = read_json(p)
    except (OSError, ValueError):
        return []
    w = d.get("warnings", []) if isinstance(d, dict) else []
    return [str(x) for x in w] if isinstance(w, list) else []


def _input_pictures(sample: str, dirs: dict, out_dir: Path) -> list[tuple[str, str]]:
    """Copy the input image and the normal maps' preview; [(relative path, caption)]."""
    out = []
    for stage, name, as_name, what in INPUTS:
        src = Path(dirs[stage]) / name if stage in dirs else None
        if src is not None and src.is_file():
            rel = f"samples/{sample}/{as_name}"
            (out_dir / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src, out_dir / rel)
            out.append((rel, what))
    return out


def build_report(dataset: str, entries: list[dict], out_dir: Path, carried: list[dict] | tuple = (),
                 previous: Path | None = None) -> str:
    """Write the report of one dataset run into ``out_dir`` and return the summary table.

    Parameters
    ----------
    dataset : str
        The dataset spec (``synthetic``, ``cape``, ...), used in the titles.
    entries : list of {"sample": name, "dirs": {stage_name: Path}}
        The artifact folders of each sample; ``dirs["evaluate"]`` holds its ``metrics.json``.
        Samples without one (failed, or not evaluated) are listed as such.
    out_dir : Path
        The folder to write into (created if needed).
    carried : list of dict
        Summaries of other normals sources (``sources.json`` of the previous report); one of
        the same source as these entries is replaced by theirs.
    previous : Path or None
        The previous report of the dataset: renders of reconstructions whose key has not
        changed are copied from it instead of drawn again.

    Returns
    -------
    str
        The mean / median table in Markdown, with a caption line naming the dataset, the
        number of samples, the normals and the registration, followed by the tables of the
        other normals sources when there are any; without ground truth, the caption alone
        (how many samples were reconstructed, the normals).
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows, missing = _load(entries)
    scored = [m for m in rows if m.get("variants")]
    no_gt = [m["sample"] for m in rows if not m.get("variants")]
    variants = _variants(rows)
    reg = _registration(rows)
    reg_label = {"none": "no registration (camera frame -> scan frame)",
                 "icp": "ICP-registered (rigid ICP onto the scan before measuring)"}.get(reg, f"registration: {reg}")
    proto = scored[0].get("protocol", {}) if scored else {}
    stats = _stats(scored, variants)
    table = summary_table(stats, variants)
    normals = normals_of(rows)
    views = sorted({str(m.get("views", "rendered")) for m in scored})
    view_label = {"icon": "views: the benchmark's own renders and cameras (ICON's <dataset>_<N>views)",
                  "rendered": "views: rendered by prepare"}
    views_text = "; ".join(view_label.get(v, f"views: {v}") for v in views) if views else "views: -"
    caption = (f"{dataset}: {len(scored)} samples, normals: {normals['label']}; {views_text}; {reg_label}; "
               f"{proto.get('n_samples', '?')} samples per mesh, seed {proto.get('seed', '?')}, "
               f"normal images {proto.get('image_size', '?')}px x 4 views")
    truthless = bool(rows) and not scored   # an images: dataset: reconstructions, nothing to measure
    if truthless:
        caption = (f"{dataset}: {len(rows)} samples reconstructed, no ground truth (nothing to measure: "
                   f"the page shows each input, the person found in it and the body fitted, its normal maps and the "
                   f"reconstruction); normals: {normals['label']}")
    if not rows:   # every sample failed before its evaluation: the report lists the failures
        caption = (f"{dataset}: no sample was reconstructed; "
                   f"{sum(1 for e in entries if e.get('error'))} failed (listed under Failed)")
    no_table = truthless or not rows
    md_table = _markdown(table)
    times = _stage_times(rows)
    current = source_summary(scored, variants, caption)
    others = [c for c in carried if c.get("source") != current["source"] and c.get("stats")]
    summaries = _ordered([current] + others) if scored else _ordered(others)
    write_json(out_dir / "sources.json", {"sources": summaries})
    side = [(_title(d), _markdown(summary_table(d["stats"], d["variants"])), d["caption"]) for d in summaries]
    warned = [(m["sample"], w) for m in rows
              for w in body_warnings(m["_entry"].get("dirs", {})) + list(m.get("warnings", []))]
    failed = [(str(e["sample"]), str(e["error"])) for e in entries if e.get("error")]

    # summary.csv
    with open(out_dir / "summary.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["sample", "variant", "chamfer_cm", "p2s_cm", "s2p_cm", "normal", "registration", "normals",
                    "checkpoint_sha256"])
        for m in scored:
            nm = m.get("normals", {})
            for v in variants:
                if v in m["variants"]:
                    e = m["variants"][v]
                    w.writerow([m["sample"], v] + [e.get(k, "") for k in ("chamfer_cm", "p2s_cm", "s2p_cm", "normal")]
                               + [e.get("registration", reg), nm.get("source", "unknown"),
                                  nm.get("checkpoint_sha256", "")])

    # metrics.json (flat)
    flat: dict[str, Any] = {"samples": len(scored), "registration": reg, "normals_source": normals["source"],
                            "normals_label": normals["label"]}
    if normals.get("checkpoint_sha256"):
        flat["checkpoint_sha256"] = normals["checkpoint_sha256"]
    flat.update(_flat(stats, variants))
    for d in summaries:   # every source's numbers too, prefixed: render_ours_chamfer_cm_mean, ...
        flat[f"{d['source']}_samples"] = d["samples"]
        flat.update({f"{d['source']}_{k}": v for k, v in _flat(d["stats"], d["variants"]).items()})
    write_json(out_dir / "metrics.json", flat)

    # summary.md
    time_table = [["stage", "mean wall (s)", "max peak (MB)", "samples"]] + [
        [s, f"{t['wall_s_mean']:.2f}", f"{t['peak_mb_max']:.0f}", str(t["samples"])] for s, t in times.items()]
    heading = f"{'Reconstructions' if truthless else 'Evaluation'}: {dataset}"
    md = [f"# {heading}", "", caption, ""] + ([] if no_table else [md_table, ""])
    if len(side) > 1:
        md += ["## By normals source", ""]
        for title, tab, cap in side:
            md += [f"### {title}", "", cap, "", tab, ""]
    if warned:
        md += ["## Warnings", ""] + [f"- {s}: {w}" for s, w in warned] + [""]
    if times:
        md += ["## Stage times", "", _markdown(time_table), ""]
    if failed:
        md += ["## Failed", ""] + [f"- {s}: {e}" for s, e in failed] + [""]
    if missing:
        md += [f"Not evaluated (failed or missing): {', '.join(missing)}", ""]
    if no_gt and not truthless:
        md += [f"No ground truth: {', '.join(no_gt)}", ""]
    (out_dir / "summary.md").write_text("\n".join(md))

    # pictures
    if scored:
        _bar_plot(out_dir / "bars.png", scored, variants, f"{dataset} per sample" +
                  (" (ICP-registered)" if reg == "icp" else ""))
    sample_pics: dict[str, list[tuple[str, str]]] = {}   # sample -> [(relative path, caption)]
    drawing: list[str] = []                              # reconstructions that could not be drawn
    for m in rows:
        dirs = dict(m["_entry"].get("dirs", {}))
        pics = [] if m.get("variants") else _input_pictures(m["sample"], dirs, out_dir)
        rel, variant, problem = _mesh_picture(m["sample"], dirs, out_dir, previous)
        if rel:
            pics.append((rel, f"reconstruction ({variant}): front | side"))
        elif problem and "complete" in dirs:
            drawing.append(f"{m['sample']}: {problem}")
        for name in PICTURES:
            src = m["_dir"] / name
            if src.is_file():
                dst = out_dir / "samples" / m["sample"] / name
                dst.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(src, dst)
                pics.append((f"samples/{m['sample']}/{name}", Path(name).stem))
        sample_pics[m["sample"]] = pics

    # index.html
    esc = html.escape
    h = ["<!DOCTYPE html>", "<html lang=\"en\">", "<head>", "<meta charset=\"utf-8\">",
         f"<title>{esc(heading)}</title>",
         "<style>body{font-family:sans-serif;margin:2em}table{border-collapse:collapse;margin:1em 0}"
         "td,th{border:1px solid #bbb;padding:3px 8px;text-align:right}th{background:#eee}"
         "img{max-width:100%;border:1px solid #ddd}.side{display:flex;gap:2em;flex-wrap:wrap}"
         "figure{margin:0}figcaption{font-size:90%;color:#444}"
         ".warn{color:#a00}</style>", "</head>", "<body>",
         f"<h1>{esc(heading)}</h1>", f"<p>{esc(caption)}</p>",
         f"<p><b>Normals:</b> {esc(SOURCE_TITLES.get(normals['source'], normals['source']))} "
         f"&mdash; {esc(normals['label'])}</p>"]
    if not no_table:
        h += ["<h2>Mean and median per variant</h2>", _html_table(table)]
    if len(side) > 1:
        h += ["<h2>By normals source</h2>", "<div class=\"side\">"]
        for d in summaries:
            h += [f"<div><h3>{esc(SOURCE_TITLES.get(d['source'], d['source']))}</h3><p>{esc(d['label'])}<br>"
                  f"{d['samples']} samples</p>", _html_table(summary_table(d["stats"], d["variants"])), "</div>"]
        h.append("</div>")
    for s_, w_ in warned:
        h.append(f"<p class=\"warn\">warning: {esc(s_)}: {esc(w_)}</p>")
    h += [
         "<p><a href=\"summary.csv\">summary.csv</a> &middot; <a href=\"summary.md\">summary.md</a> &middot; "
         "<a href=\"metrics.json\">metrics.json</a></p>"]
    if times:
        h += ["<h2>Stage times</h2>", _html_table(time_table)]
    if scored:
        h += ["<h2>Per sample</h2>", "<img src=\"bars.png\" alt=\"per-sample bar plot\">"]
    if failed:
        h += ["<h2>Failed</h2>", "<ul>"] + [f"<li class=\"warn\">{esc(s_)}: {esc(e_)}</li>" for s_, e_ in failed] \
            + ["</ul>"]
    if missing:
        h.append(f"<p>Not evaluated (failed or missing): {esc(', '.join(missing))}</p>")
    for m in rows:
        name = m["sample"]
        h.append(f"<h3 id=\"{esc(name)}\">{esc(name)}</h3>")
        if m.get("variants"):
            rows_t = [["variant", "Chamfer (cm)", "P2S (cm)", "Normal", "vertices"]] + [
                [v, _fmt(m["variants"][v]["chamfer_cm"], "c"), _fmt(m["variants"][v]["p2s_cm"], "p"),
                 _fmt(m["variants"][v]["normal"], "normal"), str(m["variants"][v].get("vertices", ""))]
                for v in variants if v in m["variants"]]
            h.append(_html_table(rows_t))
        elif not truthless:
            h.append("<p>No ground truth for this sample.</p>")
        figures = [f"<figure><img src=\"{esc(p)}\" alt=\"{esc(name)}: {esc(what)}\"><figcaption>{esc(what)}"
                   "</figcaption></figure>" for p, what in sample_pics.get(name, [])]
        if figures:
            h += ["<div class=\"side\">"] + figures + ["</div>"]
    for d_ in drawing:
        h.append(f"<p class=\"warn\">{esc(d_)}</p>")
    h += ["</body>", "</html>", ""]
    (out_dir / "index.html").write_text("\n".join(h))
    text = f"{caption}\n" if no_table else f"{caption}\n\n{md_table}\n"
    if len(side) > 1:   # both runs exist: each table under its title, the image run first
        text = "\n".join(f"== {title}\n{cap}\n\n{tab}\n" for title, tab, cap in side)
    for s_, w_ in warned:
        text += f"warning: {s_}: {w_}\n"
    for d_ in drawing:
        text += f"warning: {d_}\n"
    for s_, e_ in failed:
        text += f"failed: {s_}: {e_}\n"
    return text
