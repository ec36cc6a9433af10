"""Every published table is what tools/tables.py writes from the stored CSVs.

The README's and docs' tables (Sod, the DF regularisations, the stability suite, the
convergence study) and docs/RESULTS.md, which assembles them, must equal the tool's
output from docs/*.csv byte for byte: a table edited by hand, or a CSV rerun without
`python tools/tables.py`, fails here with the diff."""
import importlib.util
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _tables():
    name = "psph_tools_tables"
    if name not in sys.modules:
        spec = importlib.util.spec_from_file_location(name, REPO / "tools" / "tables.py")
        mod = importlib.util.module_from_spec(spec)
        sys.modules[name] = mod
        spec.loader.exec_module(mod)
    return sys.modules[name]


def test_published_tables_match_the_csvs():
    diff = _tables().differences()
    assert not diff, ("run `python tools/tables.py`; differences:\n"
                      + "\n".join(d[:3000] for d in diff.values()))


def test_every_stored_csv_has_its_tables():
    t = _tables()
    targets = {p.name for p in t.file_targets()}
    assert {"sod_table.md", "stability.md", "sod_df_reg_s_floor_0.5.md"} <= targets
    if (REPO / "docs" / "convergence.csv").exists():
        assert "convergence.md" in targets
    # the README carries the sod block, so the check above covers it
    assert "<!-- psph-table: sod -->" in (REPO / "README.md").read_text()


def test_blocks_replace_only_between_markers():
    t = _tables()
    text = ("prose before\n<!-- psph-table: sod -->\n| old |\n<!-- /psph-table -->\n"
            "prose after\n<!-- psph-table: other -->\nkept\n<!-- /psph-table -->\n")
    out = t.fill_blocks(text, {"sod": "| new |"})
    assert out == ("prose before\n<!-- psph-table: sod -->\n| new |\n<!-- /psph-table -->\n"
                   "prose after\n<!-- psph-table: other -->\nkept\n<!-- /psph-table -->\n")


def test_a_changed_csv_value_changes_the_table():
    """The renderer reads the numbers: a stale table cannot pass."""
    t = _tables()
    rows = t.read_csv(REPO / "docs" / "sod_table.csv")
    before = t.sod_table(rows)
    rows[0] = {**rows[0], "L1_rho": str(float(rows[0]["L1_rho"]) * 2)}
    assert t.sod_table(rows) != before


def test_failure_cells_come_from_the_csv_message():
    t = _tables()
    msg = ("failed: step 1268 (t = 0.1268): particle id 1080 at x = (1.06012) has S_a = 0 "
           "(rho = 0.03125, m W(0) = 0.03125) dv = [nan], de = nan; 2 particle(s) bad")
    assert t.short_failure(msg) == "fails at step 1268, t = 0.1268: S_a = 0"
