"""Every published table, from the stored CSVs, by one tool.

    python tools/tables.py            # rewrite every table file and README block
    python tools/tables.py --check    # exit 1 and show a diff where a published table
                                      # differs from what the CSVs give (tests/test_tables.py)

Sources and targets (``TARGETS``):
    docs/sod_table.csv      -> docs/sod_table.md and the README block ``sod``
                               (written by ``tools/sod_table.py --csv``)
    docs/sod_df_reg.csv     -> docs/sod_df_reg_<sets>.md, one file per ``sets`` value
                               (the DF regularisation tables; the CSV was extracted once
                               from those tables as the runs had printed them, 3 digits,
                               as their per-run CSVs were not kept; new runs of
                               ``tools/sod_table.py --csv`` have full precision)
    docs/stability.csv      -> docs/stability.md (``tools/stability_suite.py``)
    docs/convergence.csv    -> docs/convergence.md (``tools/convergence.py``)
and docs/RESULTS.md, assembled from those files and docs/results_text/*.md by
``tools/make_results.py``, which this tool runs last.

A table file starts with ``<!-- made by: COMMAND -->`` (the command that made the runs),
then the table. In README.md a table lives between ``<!-- psph-table: NAME -->`` and
``<!-- /psph-table -->``; only what lies between the markers is written.
"""
from __future__ import annotations

import argparse
import csv
import difflib
import importlib.util
import math
import re
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
README = ROOT / "README.md"


# -- formatting ------------------------------------------------------------------------
def num(v):
    """float of a CSV cell, None for an empty or non-numeric cell."""
    if v is None or v == "":
        return None
    try:
        x = float(v)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def fmt(v, spec=".2e"):
    x = num(v)
    return "" if x is None else format(x, spec)


def short_failure(status):
    """'failed: step N (t = T): particle ... has VALUES; ...' -> 'fails at step N, t = T:
    VALUES' (the first bad value only); other text is returned as it is."""
    if not status.startswith("failed"):
        return status
    m = re.match(r"failed: step (\d+) \(t = ([^)]*)\): .* has (.*?)(?: dv = .*)?; \d+ particle", status)
    if not m:
        return status[:80]
    what = m.group(3).split(" (")[0].split(", e =")[0]
    return f"fails at step {m.group(1)}, t = {m.group(2)}: {what}"


def read_csv(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


# -- the Sod tables ----------------------------------------------------------------------
SOD_HEAD = ("| scheme | kernel | L1(rho) | L1(v) | L1(p) | L1(e) | max p/p* | max dv/u* "
            "| energy drift | status |\n|---|---|---|---|---|---|---|---|---|---|")


def sod_table(rows) -> str:
    """The accuracy table of tools/sod_table.py from its rows (CSV dicts or run dicts)."""
    lines = [SOD_HEAD]
    for r in rows:
        st = "ok" if r["status"] == "ok" else short_failure(r["status"])
        lines.append(f"| {r['scheme']} | {r['kernel']} | {fmt(r.get('L1_rho'))} | {fmt(r.get('L1_v'))} "
                     f"| {fmt(r.get('L1_p'))} | {fmt(r.get('L1_e'))} | {fmt(r.get('contact_p_overshoot'), '.3f')} "
                     f"| {fmt(r.get('post_shock_dv_max_rel'), '.3f')} | {fmt(r.get('energy_rel_drift'))} | {st} |")
    return "\n".join(lines)


def sod_command(sets: str) -> str:
    """The command that made a Sod table with these --set values ('a=1 b=2')."""
    return "python tools/sod_table.py --scene sod " + " ".join(f"--set {s}" for s in sets.split())


def table_file(command: str, table: str) -> str:
    return f"<!-- made by: {command} -->\n{table}\n"


def df_reg_name(sets: str) -> str:
    return "sod_df_reg_" + "_".join(s.replace("=", "_") for s in sets.split()) + ".md"


# -- stability, convergence ----------------------------------------------------------------
def _tool(name):
    mod_name = f"psph_tools_{name}"
    if mod_name not in sys.modules:
        spec = importlib.util.spec_from_file_location(mod_name, ROOT / "tools" / f"{name}.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[mod_name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[mod_name]


STABILITY_COMMAND = "python tools/stability_suite.py --csv docs/stability.csv --md docs/stability.md"


def stability_md(rows, cases=None, kernels=None, cols=None, command=STABILITY_COMMAND) -> str:
    """docs/stability.md from the suite's rows (all cases, kernels, columns by default)."""
    s = _tool("stability_suite")
    from psph.kernels import KERNELS
    cases = list(cases or s.CASES)
    kernels = list(kernels or KERNELS)
    cols = cols or s.columns_of(("KD", "DF"), s.DEFAULT_VARIANTS)
    return s.markdown(rows, cases, kernels, cols, command)


CONVERGENCE_COMMAND = "python tools/convergence.py"


def convergence_table(rows, modes_declared=None) -> str:
    """Per scheme, kernel, h_mode: err_rel_v at each n and the measured orders between
    consecutive levels, for each (scene, h_over_dx, amplitude) group of the CSV."""
    groups = {}
    for r in rows:
        groups.setdefault((r["scene"], float(r["h_over_dx"]), float(r["amplitude"])), []).append(r)
    out = []
    for (scene, hdx, amp), rs in sorted(groups.items()):
        ns = sorted({int(r["n"]) for r in rs})
        modes = list(dict.fromkeys(r["h_mode"] for r in rs))
        out += [f"{scene}, H = {hdx:g} dx, A = {amp:g}, one period: err_rel_v = "
                "L1(v - v_exact) / L1(v_exact) at n particles, and the measured order "
                "log(err_1 / err_2) / log(n_2 / n_1) between consecutive levels."
                + ("" if "adaptive" in modes or modes_declared is None or "adaptive" in modes_declared
                   else " h_mode adaptive: not declared by the config when this was run."), "",
                "| scheme | kernel | h_mode | " + " | ".join(f"n = {n}" for n in ns) + " | "
                + " | ".join(f"order {a}-{b}" for a, b in zip(ns, ns[1:])) + " |",
                "|---|---|---|" + "---|" * (2 * len(ns) - 1)]
        by = {(r["scheme"], r["kernel"], r["h_mode"], int(r["n"])): r for r in rs}
        combos = list(dict.fromkeys((r["scheme"], r["kernel"], r["h_mode"]) for r in rs))
        for sc, k, mode in combos:
            errs, cells = [], []
            for n in ns:
                r = by.get((sc, k, mode, n))
                e = num(r.get("err_rel_v")) if r and r["status"] == "ok" else None
                errs.append(e)
                if r is None:
                    cells.append("")
                elif r["status"] != "ok":
                    cells.append("fails" + (f" ({short_failure(r['status'])})"
                                            if r["status"].startswith("failed: step") else ""))
                else:
                    cells.append(fmt(e))
            ords = []
            for (n1, e1), (n2, e2) in zip(zip(ns, errs), zip(ns[1:], errs[1:])):
                ok = e1 is not None and e2 is not None and e1 > 0 and e2 > 0
                ords.append(f"{math.log(e1 / e2) / math.log(n2 / n1):.2f}" if ok else "")
            out.append(f"| {sc} | {k} | {mode} | " + " | ".join(cells) + " | " + " | ".join(ords) + " |")
        out.append("")
    return "\n".join(out).strip()


def write_convergence(csv_path, md_path, modes_declared=None):
    """Used by tools/convergence.py after its runs."""
    text = table_file(CONVERGENCE_COMMAND, convergence_table(read_csv(csv_path), modes_declared))
    Path(md_path).write_text(text)
    print(md_path, file=sys.stderr)


# -- the targets ---------------------------------------------------------------------------
def file_targets() -> dict:
    """{path: text} of every table file the stored CSVs give."""
    out = {}
    sod_csv = DOCS / "sod_table.csv"
    if sod_csv.exists():
        out[DOCS / "sod_table.md"] = table_file("python tools/sod_table.py --scene sod --csv "
                                                "docs/sod_table.csv", sod_table(read_csv(sod_csv)))
    reg_csv = DOCS / "sod_df_reg.csv"
    if reg_csv.exists():
        by = {}
        for r in read_csv(reg_csv):
            by.setdefault(r["sets"], []).append(r)
        for sets, rs in by.items():
            out[DOCS / df_reg_name(sets)] = table_file(sod_command(sets), sod_table(rs))
    st_csv = DOCS / "stability.csv"
    if st_csv.exists():
        out[DOCS / "stability.md"] = stability_md(read_csv(st_csv)) + "\n"
    conv_csv = DOCS / "convergence.csv"
    if conv_csv.exists():
        out[DOCS / "convergence.md"] = table_file(CONVERGENCE_COMMAND, convergence_table(read_csv(conv_csv)))
    return out


def readme_blocks() -> dict:
    """{name: markdown} of the README's table blocks."""
    out = {}
    sod_csv = DOCS / "sod_table.csv"
    if sod_csv.exists():
        out["sod"] = sod_table(read_csv(sod_csv))
    return out


BLOCK = re.compile(r"(<!-- psph-table: (\w+) -->\n)(.*?)(<!-- /psph-table -->)", re.S)


def fill_blocks(text: str, blocks: dict) -> str:
    """``text`` with every marked block replaced by its table (unknown names kept)."""
    def sub(m):
        name = m.group(2)
        if name not in blocks:
            return m.group(0)
        return m.group(1) + blocks[name].strip() + "\n" + m.group(4)
    return BLOCK.sub(sub, text)


def results_page(files: dict) -> str:
    """docs/RESULTS.md as tools/make_results.py assembles it from ``files`` (the table
    files as they would be written) and docs/results_text."""
    mr = _tool("make_results")
    return mr.assemble(lambda name: files.get(DOCS / name, (DOCS / name).read_text()
                                              if (DOCS / name).exists() else None))


def expected() -> dict:
    """{path: text} of everything this tool writes."""
    files = file_targets()
    out = dict(files)
    out[README] = fill_blocks(README.read_text(), readme_blocks())
    out[DOCS / "RESULTS.md"] = results_page(files)
    return out


def differences() -> dict:
    """{path: unified diff} where a published file differs from what the CSVs give."""
    out = {}
    for path, text in expected().items():
        old = path.read_text() if path.exists() else ""
        if old != text:
            out[path] = "".join(difflib.unified_diff(
                old.splitlines(True), text.splitlines(True), f"{path.name} (published)",
                f"{path.name} (from the CSVs)", n=1))
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--check", action="store_true", help="compare only; exit 1 on a difference")
    args = ap.parse_args(argv)
    if args.check:
        diff = differences()
        for path, d in diff.items():
            print(d)
        print(f"tables: {len(diff)} file(s) differ from the CSVs" if diff else "tables: all up to date")
        return 1 if diff else 0
    for path, text in expected().items():
        if not path.exists() or path.read_text() != text:
            path.write_text(text)
            print(f"wrote {path.relative_to(ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
