"""Assemble docs/RESULTS.md from the tables the tools wrote into docs/ (each table file
starts with an HTML comment holding the command that made it) and the text sections in
docs/results_text/*.md (hand-written conclusions, each naming its own commands).

    python tools/make_results.py

(``python tools/tables.py`` rewrites the tables from the CSVs and then this page.)
"""
from __future__ import annotations

import re
from pathlib import Path

DOCS = Path(__file__).resolve().parents[1] / "docs"

SECTIONS = [
    ("Sod shock tube, all kernels x schemes (default setup, t = 0.2)", "sod_table.md"),
    ("DF regularisation: eps_df = 0.01", "sod_df_reg_eps_df_0.01.md"),
    ("DF regularisation: eps_df = 0.05", "sod_df_reg_eps_df_0.05.md"),
    ("DF regularisation: s_floor = 0.5", "sod_df_reg_s_floor_0.5.md"),
    ("DF regularisation: eps_df = 0.05, s_floor = 0.5", "sod_df_reg_eps_df_0.05_s_floor_0.5.md"),
    ("DF regularisation: df_norm = moment, eps_df = 0.01", "sod_df_reg_df_norm_moment_eps_df_0.01.md"),
    ("DF regularisation: df_norm = moment, eps_df = 0.05", "sod_df_reg_df_norm_moment_eps_df_0.05.md"),
    ("DF with av_kernel = base", "sod_df_reg_av_kernel_base.md"),
    ("Stability suite: hard cases x kernels x schemes", "stability.md"),
    ("Convergence on the smooth sound wave: kernels x schemes x h_mode", "convergence.md"),
]


def assemble(read=None) -> str:
    """The page's text; ``read(name)`` gives the text of docs/NAME or None (default: the
    files as they are; tools/tables.py passes the tables it would write)."""
    if read is None:
        def read(name):
            f = DOCS / name
            return f.read_text() if f.exists() else None
    out = ["# psph results", "",
           "Made by `python tools/make_results.py` from the tables the tools wrote; the "
           "command that made each table is given under it. CPU numbers are from the "
           "2-core development machine.", ""]
    for path in sorted((DOCS / "results_text").glob("*.md")):
        out += [path.read_text().strip(), ""]
    for title, name in SECTIONS:
        text = read(name)
        if text is None:
            continue
        m = re.match(r"<!-- made by: (.*?) -->\n", text)
        cmd = m.group(1).strip() if m else "(unknown)"
        table = text[m.end():] if m else text
        out += [f"## {title}", "", table.strip(), "", f"Command: `{cmd}`", ""]
    return "\n".join(out)


def main():
    (DOCS / "RESULTS.md").write_text(assemble())
    print(DOCS / "RESULTS.md")


if __name__ == "__main__":
    main()
