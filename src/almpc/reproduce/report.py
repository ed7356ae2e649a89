"""The report: ``DIR/index.html`` (self-contained: figures inlined as base64 PNG, no external file) and
``DIR/report.md`` (figures as PNG and SVG files under ``DIR/figures/``).

Top: the summary table of every claim (paper vs ours, verdict); then one section per paper item with
the claim, the table, the figure and the exact command; last the environment and the task counts.
"""

from __future__ import annotations

import base64
import html
import io
import json
import platform
import subprocess
from pathlib import Path

import numpy as np

from almpc.experiments import paper
from almpc.reproduce.claims import CLAIMS, Claim
from almpc.reproduce.sections import SECTIONS, SectionResult

CONTROLLER_LABELS = {"nominal": "Nominal", "nominal_l1": "Nominal+L1", "static": "Static",
                     "static_ua": "Static+UA", "static_ol": "Static+OL", "adaptive": "Adaptive"}


# --- figures (matplotlib, Agg) -----------------------------------------------------------------------------
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _records(flights: list[dict]):
    from almpc.flight import read_npz

    return [(f, read_npz(f["path"])) for f in flights]


def fig_positions(result: SectionResult):
    """Per-axis position over time of every controller of the first seed, and the reference."""
    if not result.flights:
        return None
    plt = _plt()
    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    ref_drawn = False
    for f, r in _records(result.flights[0]):
        for k, ax in enumerate(axes):
            ax.plot(r.t, r.x_true[:, k], lw=1, label=CONTROLLER_LABELS.get(f["controller"], f["controller"])
                    + (" (crashed)" if r.crashed else ""))
            if not ref_drawn:
                ax.plot(r.t, r.x_des[:, k], "k--", lw=1, label="reference")
        ref_drawn = True
    for k, ax in enumerate(axes):
        ax.set_ylabel(f"{'xyz'[k]} [m]")
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    axes[0].legend(ncol=4, fontsize=7, loc="upper right")
    axes[0].set_title(f"{result.name}: position per axis (seed {result.config['seed']})")
    return fig


def fig_crmse(result: SectionResult):
    """Cumulative RMSE over loops per controller, one panel per trajectory (mean over seeds)."""
    if not result.rows:
        return None
    plt = _plt()
    refs = list(dict.fromkeys(r["reference"] for r in result.rows))
    fig, axes = plt.subplots(1, len(refs), figsize=(5 * len(refs), 3.6), squeeze=False)
    for ax, ref in zip(axes[0], refs, strict=True):
        for r in (r for r in result.rows if r["reference"] == ref):
            values = np.asarray(r["loop_rmse_m"], float)
            ax.plot(np.arange(1, values.size + 1), np.cumsum(values), "o-",
                    label=CONTROLLER_LABELS.get(r["controller"], r["controller"]))
        ax.set(title=ref, xlabel="loop", ylabel="CRMSE [m]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return fig


def fig_hyperparams(result: SectionResult):
    """Batch size x learning rate heat maps of the first and the last loop's RMSE (``rmse_loop_<k>_m``);
    red cells: seeds that crashed before that loop ended ("crash" when all did)."""
    from almpc.reproduce.claims import _loops_of

    loops = _loops_of(result.rows)
    if not loops:
        return None
    plt = _plt()
    batches = sorted({r["batch_size"] for r in result.rows})
    lrs = sorted({r["lr"] for r in result.rows}, reverse=True)
    shown = sorted({loops[0], loops[-1]})
    fig, axes = plt.subplots(1, len(shown), figsize=(5 * len(shown), 3.8), squeeze=False)
    for ax, k in zip(axes[0], shown, strict=True):
        grid = np.full((len(batches), len(lrs)), np.nan)
        crashed = np.zeros_like(grid, int)
        seeds = np.ones_like(grid, int)
        for r in result.rows:
            i, j = batches.index(r["batch_size"]), lrs.index(r["lr"])
            grid[i, j], crashed[i, j] = r[f"rmse_loop_{k}_m"], r.get(f"count_crashed_by_loop_{k}", 0)
            seeds[i, j] = r["seeds"]
        im = ax.imshow(grid, cmap="viridis_r")
        for i in range(len(batches)):
            for j in range(len(lrs)):
                c = crashed[i, j]
                text = "crash" if c == seeds[i, j] else f"{grid[i, j]:.3f}" + (f" X{c}" if c else "")
                ax.text(j, i, text, ha="center", va="center", color="w" if c else "k", fontsize=9,
                        bbox={"facecolor": "red", "alpha": 0.6} if c else None)
        ax.set_xticks(range(len(lrs)), [f"{v:g}" for v in lrs])
        ax.set_yticks(range(len(batches)), [str(b) for b in batches])
        ax.set(xlabel="learning rate", ylabel="batch size", title=f"RMSE of loop {k}")
        fig.colorbar(im, ax=ax, label="RMSE [m]")
    return fig


def fig_mass_growth(result: SectionResult):
    """Forward error and added mass over time (first seed), every variant."""
    if not result.flights:
        return None
    from almpc.sim import get_scenario

    plt = _plt()
    sc = get_scenario("mass_growth")
    fig, (a0, a1) = plt.subplots(2, 1, figsize=(9, 5.5), sharex=True)
    t_max = 0.0
    for f, r in _records(result.flights[0]):
        label = f["controller"] + (" gain lock" if f["options"].get("gain_lock") else "")
        a0.plot(r.t, r.forward_error, lw=0.8, label=label + (" (crashed)" if r.crashed else ""))
        t_max = max(t_max, float(r.t[-1]) if len(r.t) else 0.0)
    t = np.linspace(0, t_max, 500)
    events = np.minimum(np.floor(t / sc.mass_growth_period), sc.mass_growth_events)
    a1.step(t, 1e3 * sc.mass_growth * events, where="post")
    a0.set(ylabel="forward error", yscale="log", title="mass growth: forward error (seed "
           f"{result.config['seed']})")
    a1.set(ylabel="added mass [g]", xlabel="t [s]")
    a0.legend(fontsize=8)
    for ax in (a0, a1):
        ax.grid(alpha=0.3)
    return fig


def fig_bars(result: SectionResult, key: str = "controller"):
    """Position RMSE per trajectory and controller/variant (mean ± std over seeds)."""
    if not result.rows:
        return None
    plt = _plt()
    refs = list(dict.fromkeys(r["reference"] for r in result.rows))
    names = list(dict.fromkeys(r[key] for r in result.rows))
    fig, ax = plt.subplots(figsize=(11, 4))
    width = 0.8 / len(names)
    for k, name in enumerate(names):
        rows = {r["reference"]: r for r in result.rows if r[key] == name}
        y = [rows[ref]["position_rmse_m"] if ref in rows else np.nan for ref in refs]
        e = [rows[ref]["position_rmse_m_std"] if ref in rows else np.nan for ref in refs]
        ax.bar(np.arange(len(refs)) + k * width, y, width, yerr=e, label=CONTROLLER_LABELS.get(name, name))
    ax.set_xticks(np.arange(len(refs)) + 0.4 - width / 2, refs, fontsize=8)
    ax.set(ylabel="position RMSE [m]", title=f"{result.name}: position RMSE per trajectory")
    ax.legend(fontsize=7, ncol=3)
    ax.grid(alpha=0.3, axis="y")
    return fig


def fig_test_trajectories(result: SectionResult):
    """Fig. 4: the six test trajectories (ramp + one loop), each in the plane of its two widest axes."""
    from almpc.trajectories import TEST_TRAJECTORIES, get_reference

    plt = _plt()
    fig, axes = plt.subplots(1, len(TEST_TRAJECTORIES), figsize=(3 * len(TEST_TRAJECTORIES), 3))
    for ax, name in zip(axes, TEST_TRAJECTORIES, strict=True):
        ref = get_reference(name)
        p = np.asarray(ref.flat(np.linspace(0, ref.duration(1.0), 600)).pos, float)
        a, b = sorted(np.argsort(np.ptp(p, axis=0))[-2:])  # the plane the trajectory lies in
        ax.plot(p[:, a], p[:, b])
        ax.set(xlabel=f"{'xyz'[a]} [m]", ylabel=f"{'xyz'[b]} [m]")
        ax.set_title(name, fontsize=9)
        ax.set_aspect("equal", "datalim")
        ax.grid(alpha=0.3)
    return fig


def fig_wind_line(result: SectionResult):
    """Fig. 7: x position over time against the line, and the RMSE per 5 s window (first seed)."""
    if not result.flights:
        return None
    plt = _plt()
    fig, (a0, a1) = plt.subplots(2, 1, figsize=(9, 5.5))
    for k, (f, r) in enumerate(_records(result.flights[0])):
        if k == 0:
            a0.plot(r.t, r.x_des[:, 0], "k--", lw=1, label="reference")
        a0.plot(r.t, r.x_true[:, 0], lw=1, label=CONTROLLER_LABELS.get(f["controller"], f["controller"]))
    for row in result.rows:
        values = np.asarray(row["window_rmse_m"], float)
        a1.plot(np.arange(1, values.size + 1), values, "o-", label=CONTROLLER_LABELS.get(row["controller"]))
    a0.set(xlabel="t [s]", ylabel="x [m]", title="wind gusts along +x while flying a line")
    a1.set(xlabel="5 s window after the ramp", ylabel="position RMSE [m]")
    for ax in (a0, a1):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return fig


def fig_table_iv(result: SectionResult):
    """v and w RMSE (horizon 0.1 s) per trajectory for every model, mean over seeds."""
    if not result.rows:
        return None
    plt = _plt()
    refs = [r["reference"] for r in result.rows]
    fig, axes = plt.subplots(1, 2, figsize=(12, 3.8))
    for ax, q, unit in zip(axes, ("v", "w"), ("m/s", "rad/s"), strict=True):
        models = [k[len(q) + 6:] for k in result.rows[0]
                  if k.startswith(f"{q}_rmse_") and not k.endswith("_std")]
        width = 0.8 / max(len(models), 1)
        for k, m in enumerate(models):
            ax.bar(np.arange(len(refs)) + k * width, [r.get(f"{q}_rmse_{m}", np.nan) for r in result.rows],
                   width, label=m)
        ax.set_xticks(np.arange(len(refs)) + 0.4 - width / 2, refs, fontsize=7, rotation=20)
        ax.set(ylabel=f"{q} RMSE [{unit}]", yscale="log", title=f"{q} RMSE at 0.1 s")
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3, axis="y")
    return fig


FIGURES = {
    "payload": (fig_positions,), "mixed_props": (fig_positions,), "wind": (fig_positions,),
    "trajectories": (fig_test_trajectories, fig_bars), "ua_ablation": (lambda r: fig_bars(r, "variant"),),
    "loops": (fig_crmse,), "mass_growth": (fig_mass_growth,), "hyperparams": (fig_hyperparams,),
    "table_iv": (fig_table_iv,), "wind_line": (fig_wind_line,),
}


def _extra():
    from almpc.reproduce import extra_report

    return extra_report


def _save(fig, folder: Path, stem: str) -> tuple[str, Path]:
    """PNG (base64, for the HTML) and PNG + SVG files."""
    plt = _plt()
    folder.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    fig.tight_layout()
    fig.savefig(buf, format="png", dpi=90)
    (folder / f"{stem}.png").write_bytes(buf.getvalue())
    fig.savefig(folder / f"{stem}.svg")
    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode(), folder / f"{stem}.png"


# --- environment ---------------------------------------------------------------------------------------
def git_commit() -> str:
    """The checkout's short commit, marked when tracked files have uncommitted changes."""
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                timeout=5, cwd=Path(__file__).parent).stdout.strip() or "unknown"
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True,
                               text=True, timeout=5, cwd=Path(__file__).parent).stdout.strip()
        return commit + (" (uncommitted changes)" if dirty else "")
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def environment(executor_description: str, wall_s: float, counts: dict, commit: str | None = None) -> dict:
    """Versions, machine, commit (``commit``: the one read when the run started), executor, wall time."""
    import importlib.metadata as md

    from almpc import __version__

    versions = {"almpc": __version__, "python": platform.python_version()}
    for pkg in ("numpy", "scipy", "numba", "torch", "casadi", "ray", "matplotlib"):
        try:
            versions[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            continue
    commit = commit or git_commit()
    import os

    return {"versions": versions, "machine": f"{platform.node()}, {platform.machine()}, {os.cpu_count()} "
            f"cores, {platform.platform()}", "commit": commit, "executor": executor_description,
            "wall_s": round(wall_s, 1), "tasks": counts}


# --- the documents -------------------------------------------------------------------------------------
def _claims(results: dict[str, SectionResult]) -> list[Claim]:
    out = []
    table = {**CLAIMS, **_extra().CLAIMS}
    for name, result in results.items():
        if not result.per_seed:
            continue
        try:
            out += table[name](result.rows, result.per_seed)
        except Exception as err:  # noqa: BLE001 - one section's claims must not stop the report
            out.append(Claim(name, SECTIONS[name][0], "the section's claims could not be computed", "",
                             f"{type(err).__name__}: {err}", "n/a"))
    return out


def md_to_html(text: str) -> str:
    """The little markdown the sections' extra text uses: ``| a | b |`` tables, ``**bold**``,
    ```code```, paragraphs."""
    import re

    def inline(t: str) -> str:
        t = html.escape(t)
        t = re.sub(r"\*\*(.+?)\*\*", r"<b>\1</b>", t)
        return re.sub(r"`(.+?)`", r"<code>\1</code>", t)

    out, table = [], []
    for line in text.splitlines() + [""]:
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if not all(set(c) <= set("-: ") for c in cells):
                table.append(cells)
            continue
        if table:
            head = "".join(f"<th>{inline(c)}</th>" for c in table[0])
            body = "".join("<tr>" + "".join(f"<td>{inline(c)}</td>" for c in r) + "</tr>" for r in table[1:])
            out.append(f"<div class='scroll'><table><tr>{head}</tr>{body}</table></div>")
            table = []
        if line.strip():
            out.append(f"<p>{inline(line)}</p>")
    return "".join(out)


def extra_markdown(name: str, result: SectionResult) -> str:
    """The markdown under a section's table (the paper's numbers beside ours, goal lines), or ''."""
    make = _extra().EXTRA.get(name)
    return make(result) if make is not None else ""


def _html_table(rows: list[dict]) -> str:
    md = paper.markdown_mean_std(rows).strip().splitlines()
    head = [c.strip() for c in md[0].strip("|").split("|")]
    body = [[c.strip() for c in line.strip("|").split("|")] for line in md[2:]]
    cells = "".join(f"<th>{html.escape(c)}</th>" for c in head)
    lines = "".join("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in r) + "</tr>" for r in body)
    return f"<div class='scroll'><table><tr>{cells}</tr>{lines}</table></div>"


def _claims_html(claims: list[Claim]) -> str:
    rows = "".join(
        f"<tr class='{c.verdict.replace(' ', '-').replace('/', '')}'>"
        f"<td><a href='#{c.section}'>{c.section}</a></td>"
        f"<td>{html.escape(c.item)}</td><td>{html.escape(c.claim)}</td><td>{html.escape(c.paper)}</td>"
        f"<td>{html.escape(c.ours)}</td><td>{c.verdict}</td></tr>" for c in claims)
    return ("<table id='summary'><tr><th>section</th><th>paper item</th><th>claim</th><th>paper</th>"
            f"<th>ours (mean ± std over seeds)</th><th>verdict</th></tr>{rows}</table>")


def _claims_md(claims: list[Claim]) -> str:
    lines = ["| section | paper item | claim | paper | ours | verdict |", "|---|---|---|---|---|---|"]
    lines += [f"| {c.section} | {c.item} | {c.claim} | {c.paper} | {c.ours} | {c.verdict} |" for c in claims]
    return "\n".join(lines) + "\n"


# After load: <body data-images=N data-images-loaded=K>, and a warning line if an image did not decode
# (the browser test reads these attributes from the DOM).
IMAGE_CHECK = ("window.addEventListener('load',function(){var i=document.images,k=0;"
               "for(var j=0;j<i.length;j++){if(i[j].complete&&i[j].naturalWidth>0)k++;}"
               "document.body.dataset.images=i.length;"
               "document.body.dataset.imagesLoaded=k;if(k<i.length){var p=document.createElement('p');"
               "p.textContent=(i.length-k)+' image(s) did not load';document.body.prepend(p);}});")

CSS = ("body{font-family:sans-serif;max-width:1200px;margin:auto;padding:1em}table{border-collapse:collapse;"
       "font-size:12px}td,th{border:1px solid #ccc;padding:2px 5px}tr.met td:last-child{background:#cfc}"
       "tr.not-met td:last-child{background:#fcc}tr.different td:last-child{background:#ffc}"
       ".scroll{overflow-x:auto}code{background:#eee;padding:1px 3px}img{max-width:100%}")


def _failures_md(failures: list[dict]) -> str:
    if not failures:
        return ""
    return "## Failed tasks\n\n" + "".join(f"- {f['task']}: {f['error']}\n" for f in failures) + "\n"


def _section_doc(name: str) -> str | None:
    import importlib

    from almpc.reproduce.sections import CUSTOM

    if name in CUSTOM:
        module = importlib.import_module(CUSTOM[name][0].split(":")[0])
        if CUSTOM[name][0].startswith("almpc.reproduce.own:"):  # one module holds several: the function's
            return getattr(module, CUSTOM[name][0].split(":")[1]).__doc__
        return module.__doc__
    if name in ("faults", "soak"):
        return importlib.import_module(f"almpc.experiments.{name}").__doc__
    return paper.EXPERIMENTS[SECTIONS[name][2]].__doc__


def write_report(out: str | Path, results: dict[str, SectionResult], env: dict, failures: list[dict],
                 command: str) -> tuple[Path, Path]:
    """Write ``out/index.html`` and ``out/report.md`` (figures under ``out/figures``)."""
    from almpc.reproduce.claims import __doc__ as verdict_doc

    out = Path(out)
    claims = _claims(results)
    figures = out / "figures"
    html_parts, md_parts = [], []
    for name, result in results.items():
        item, title = SECTIONS[name][0], SECTIONS[name][1]
        fn_doc = (_section_doc(name) or "").strip()
        section_claims = [c for c in claims if c.section == name]
        imgs_html, imgs_md = [], []
        for k, make in enumerate(FIGURES.get(name, _extra().FIGURES.get(name, ()))):
            try:
                fig = make(result)
            except Exception as err:  # noqa: BLE001 - a figure that cannot be drawn is reported, not fatal
                imgs_html.append(f"<p class='error'>figure failed: {html.escape(repr(err))}</p>")
                imgs_md.append(f"figure failed: `{err!r}`")
                continue
            if fig is None:
                continue
            b64, png = _save(fig, figures, f"{name}_{k}")
            imgs_html.append(f"<img alt='{name} figure {k}' src='data:image/png;base64,{b64}'>")
            svg = png.with_suffix(".svg").relative_to(out)
            imgs_md.append(f"![{name} figure {k}]({png.relative_to(out)}) ([svg]({svg}))")
        fail = "".join(f"<p class='error'>failed: {html.escape(f)}</p>" for f in result.failures)
        table = _html_table(result.rows) if result.rows else "<p>(no completed seed)</p>"
        try:
            extra = extra_markdown(name, result)
        except Exception as err:  # noqa: BLE001 - reported in the section, not fatal
            extra = f"extra table failed: `{err!r}`"
        table += md_to_html(extra)
        html_parts.append(
            f"<section id='{name}'><h2>{html.escape(item)}: {html.escape(title)} (<code>{name}</code>)</h2>"
            f"<p>{html.escape(fn_doc)}</p>{_claims_html(section_claims) if section_claims else ''}"
            f"{fail}{table}{''.join(imgs_html)}<p>command: <code>{html.escape(result.command)}</code> "
            f"(the same per-seed rows); section wall time {result.wall_s:.0f} s, task CPU time "
            f"{result.cpu_s:.0f} s</p></section>")
        md_parts.append(
            f"## {item}: {title} (`{name}`)\n\n{fn_doc}\n\n"
            + (_claims_md(section_claims) + "\n" if section_claims else "")
            + "".join(f"failed: {f}\n\n" for f in result.failures)
            + (paper.markdown_mean_std(result.rows) if result.rows else "(no completed seed)\n") + "\n"
            + (extra + "\n" if extra else "")
            + "\n\n".join(imgs_md) + f"\n\ncommand: `{result.command}`; section wall time "
            f"{result.wall_s:.0f} s, task CPU time {result.cpu_s:.0f} s\n")
    fails_html = "".join(f"<li>{html.escape(f['task'])}: {html.escape(f['error'])}</li>" for f in failures)
    env_json = html.escape(json.dumps(env, indent=1))
    doc = (f"<!doctype html><html><head><meta charset='utf-8'><title>almpc: the paper reproduced</title>"
           f"<style>{CSS}</style></head><body><h1>almpc: Saviolo et al. (T-RO 2023) reproduced</h1>"
           f"<p>command: <code>{html.escape(command)}</code>; wall time {env['wall_s']:.0f} s; tasks "
           f"{html.escape(json.dumps(env['tasks']))}</p><h2 id='claims'>Summary of the claims</h2>"
           f"{_claims_html(claims)}<pre>{html.escape(verdict_doc.strip())}</pre>"
           f"<p>{html.escape(paper.AGGREGATION_NOTE)}</p>"
           + (f"<h2>Failed tasks</h2><ul id='failures'>{fails_html}</ul>" if failures else "")
           + "".join(html_parts)
           + f"<section id='environment'><h2>Environment</h2><pre>{env_json}</pre></section>"
           f"<script>{IMAGE_CHECK}</script></body></html>")
    index = out / "index.html"
    index.write_text(doc)
    write_summary(out, claims, env, command)
    md = out / "report.md"
    md.write_text(f"# almpc: Saviolo et al. (T-RO 2023) reproduced\n\ncommand: `{command}`\n\n"
                  f"## Summary of the claims\n\n{_claims_md(claims)}\n{verdict_doc.strip()}\n\n"
                  f"{paper.AGGREGATION_NOTE}\n\n"
                  + _failures_md(failures)
                  + "\n".join(md_parts)
                  + f"\n## Environment\n\n```json\n{json.dumps(env, indent=1)}\n```\n")
    return index, md


# --- the summary for the README ------------------------------------------------------------------------
SUMMARY_FILE = "summary.json"


def write_summary(out: Path, claims: list[Claim], env: dict, command: str) -> Path:
    """``out/summary.json``: every claim and the run's environment (what ``--summary-md`` reads)."""
    import dataclasses

    from almpc.flight.record import dumps_strict

    path = Path(out) / SUMMARY_FILE
    path.write_text(dumps_strict({"command": command, "environment": env,
                                  "claims": [dataclasses.asdict(c) for c in claims]}, indent=1))
    return path


def summary_markdown(out: str | Path) -> str:
    """The README's results block from a finished run's ``summary.json``: the command, commit,
    machine and wall time, the verdict counts and the table of every claim (paper vs ours)."""
    path = Path(out) / SUMMARY_FILE
    if not path.is_file():
        raise FileNotFoundError(f"--summary-md: no {SUMMARY_FILE} in {out} "
                                f"(run almpc reproduce --out {out} first)")
    data = json.loads(path.read_text())
    env, claims = data["environment"], [Claim(**c) for c in data["claims"]]
    counts: dict[str, int] = {}
    for c in claims:
        counts[c.verdict] = counts.get(c.verdict, 0) + 1
    tally = ", ".join(f"{n} {v}" for v, n in sorted(counts.items(), key=lambda kv: -kv[1])) or "no claims"
    tasks = env.get("tasks", {})
    head = (f"`{data['command']}` (commit {env.get('commit', '?')}, {env.get('executor', '?')}, "
            f"{env.get('machine', '?')}; wall time {env.get('wall_s', float('nan')):.0f} s; tasks "
            f"{tasks.get('cached', 0)} cached, {tasks.get('new', 0)} new, {tasks.get('failed', 0)} failed).")
    if env.get("redrawn_from_code_digests"):
        digests = ", ".join(f"{d[:12]} ({n})" for d, n in env["redrawn_from_code_digests"].items())
        head += f" Redrawn from the cache (`--redraw`): the tasks were computed by code digest {digests}."
    return (f"{head}\n\n{len(claims)} claims: {tally}. The full report (every section's table, figure "
            "and command): `almpc reproduce --out DIR`, then open `DIR/index.html` (docs/reproduce.md).\n\n"
            + _claims_md(claims))
