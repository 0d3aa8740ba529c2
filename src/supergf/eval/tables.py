"""Result tables of the docs, generated from the eval JSON kept beside them.

A table in README.md or docs/*.md sits between `<!-- table:NAME -->` and `<!-- /table -->`; NAME
names an entry of TABLES: the JSON of docs/results/ it reads, one an eval command wrote
(`eval-real`'s real.json as eval-real.json or eval-real-sift.json, `eval-town --json`, the demo's
demo.json, scripts/town_val_one_pass.py's JSON), and the formatter that turns it into markdown. `write_tables` rewrites
each block from its JSON; `stale_tables` names the blocks that differ from it.
"""

from __future__ import annotations

import json
import re
from functools import partial
from pathlib import Path
from typing import Any, Callable

from supergf.errors import SupergfError

ROOT = Path(__file__).resolve().parents[3]
RESULTS_DIR = ROOT / "docs" / "results"
BLOCK = re.compile(r"(<!-- table:(?P<name>[a-z0-9-]+) -->\n)(?P<body>.*?)(<!-- /table -->)", re.S)
KS = (1, 5, 10)


class TableError(SupergfError):
    pass


def eval_real_table(results: dict[str, Any]) -> str:
    """One row per preset, one R@1 / R@5 / R@10 cell per check (in %); the best R@1 of each check
    among the presets of one frontend in bold."""
    checks, recall = results["checks"], results["recall"]
    best = {(_frontend(row), check): max(round(r[check]["R@1"], 1) for n, r in recall.items()
                                         if _frontend(n) == _frontend(row))
            for row in recall for check in checks}
    lines = ["| preset | " + " | ".join(checks) + " |", "|---" * (len(checks) + 1) + "|"]
    for row, per_check in recall.items():
        cells = [_cell(per_check[check], best[_frontend(row), check]) for check in checks]
        lines.append(f"| {row} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def one_pass_table(results: dict[str, Any], frontend: str) -> str:
    """A town's single-pass retrieval of the presets of one frontend (scripts/town_val_one_pass.py):
    one row per preset, one R@1 / R@5 / R@10 cell per condition and over all queries (in %)."""
    recall = {name: row["recall"] for name, row in results["presets"].items() if _frontend(name) == frontend}
    return eval_real_table({"checks": list(next(iter(recall.values()))), "recall": recall})


def eval_real_r1_table(results: dict[str, Any]) -> str:
    """The README's short form: R@1 (in %) per check, one row per preset."""
    checks, recall = results["checks"], results["recall"]
    lines = ["| preset | R@1: " + " / ".join(checks) + " |", "|---|---|"]
    lines += [f"| `{row}` | " + " / ".join(f"{per_check[check]['R@1']:.1f}" for check in checks) + " |"
              for row, per_check in recall.items()]
    return "\n".join(lines) + "\n"


def _frontend(row: str) -> str:
    return row.partition("=")[0].rsplit("-", 1)[-1]


def _cell(recall: dict[str, float], best: float) -> str:
    values = [f"{recall[f'R@{k}']:.1f}" for k in KS]
    if round(recall["R@1"], 1) == best:
        values[0] = f"**{values[0]}**"
    return " / ".join(values)


def eval_town_tables(results: list[dict[str, Any]]) -> str:
    """The paper's three tables of `eval-town --json` (`supergf.eval.town.markdown_tables`)."""
    from supergf.eval.town import markdown_tables, results_from_json

    return markdown_tables(results_from_json(results))


def single_pass_table(results: list[dict[str, Any]]) -> str:
    """The single-pass retrieval of `eval-town --json` alone: one row per method, R@1 / R@5 / R@10
    (in %) per condition."""
    conds = list(results[0]["single_pass"])
    lines = ["| method | " + " | ".join(conds) + " |", "|---" * (len(conds) + 1) + "|"]
    for result in results:
        cells = [" / ".join(f"{result['single_pass'][c][str(k)]:.1f}" for k in KS) for c in conds]
        lines.append(f"| {result['name']} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def rejection_tables(results: list[dict[str, Any]]) -> str:
    """Precision and recall (in %) at each minimum confidence of a town's `eval-town --json` (or the
    demo's demo.json), one row per method and minimum, then what the default writes and rejects."""
    from supergf.localization.verify import DEFAULT_MIN_CONFIDENCE

    conds = list(results[0]["rejection"])
    header = ["retrieval", "minimum confidence"] + [f"{c} {measure}" for c in conds for measure in ("precision", "recall")]
    lines = ["| " + " | ".join(header) + " |", "|---" * len(header) + "|"]
    for result in results:
        tables = [result["rejection"][c] for c in conds]
        for rows in zip(*(table["minima"] for table in tables)):
            cells = [_percent(row[measure]) for row in rows for measure in ("precision", "recall")]
            lines.append(f"| {result['name']} | {_minimum(rows[0]['min_confidence'], DEFAULT_MIN_CONFIDENCE)} | "
                         + " | ".join(cells) + " |")
    metres, _, degrees = results[0]["rejection"][conds[0]]["threshold"].partition("m,")  # "5m,10deg"
    lines += ["", f"At the default minimum {DEFAULT_MIN_CONFIDENCE:g} (wrong: a written pose not within "
                  f"{metres} m / {degrees.removesuffix('deg')}°; right: a PnP pose within it):", ""]
    for result in results:
        clauses = [_default_clause(c, result["rejection"][c], DEFAULT_MIN_CONFIDENCE) for c in conds]
        lines.append(f"- {result['name']}: " + "; ".join(clauses) + ".")
    return "\n".join(lines) + "\n"


def _minimum(value: float, default: float) -> str:
    if value == 0:
        return "0 (every PnP pose written)"
    return f"**{value:g} (the default)**" if value == default else f"{value:g}"


def _percent(value: float) -> str:
    return "–" if value != value else f"{value:.1f}"  # NaN: nothing written


def _default_clause(condition: str, table: dict[str, Any], default: float) -> str:
    """What the default minimum writes of one condition's queries, and the wrong poses among them."""
    (row,) = [row for row in table["minima"] if row["min_confidence"] == default]
    wrong = row["wrong_poses"]
    described = "none wrong" if not wrong else (
        f"{len(wrong)} wrong ({_span([w['position'] for w in wrong], _unit)} m and "
        f"{_span([w['rotation_deg'] for w in wrong], _unit)}° off, {_span([w['num_inliers'] for w in wrong], str)} "
        f"inliers, confidence {_span([w['confidence'] for w in wrong], '{:.3f}'.format)})")
    return (f"{condition} {row['written']} of {table['num_queries']} written, {described}, rejected "
            f"{row['rejected_right']} right, {table['num_queries'] - table['num_posed']} without a PnP pose")


def _span(values: list, text: Callable[[Any], str]) -> str:
    low, high = text(min(values)), text(max(values))
    return low if low == high else f"{low} to {high}"


def _unit(value: float) -> str:
    """Metres or degrees: one decimal below 10, whole units above."""
    return f"{value:.1f}" if value < 10 else f"{value:.0f}"


# marker name -> (the JSON of docs/results/ it reads, its formatter)
TABLES: dict[str, tuple[str, Callable[[Any], str]]] = {
    "eval-real": ("eval-real", eval_real_table),
    "eval-real-r1": ("eval-real", eval_real_r1_table),
    "eval-real-sift": ("eval-real-sift", eval_real_table),
    "eval-town-val": ("eval-town-val", eval_town_tables),
    "eval-town-val-single-pass": ("eval-town-val", single_pass_table),
    "eval-town-val-rejection": ("eval-town-val", rejection_tables),
    "demo": ("demo", eval_town_tables),
    "demo-rejection": ("demo", rejection_tables),
    "town-val-one-pass-xfeat": ("town-val-one-pass", partial(one_pass_table, frontend="xfeat")),
    "town-val-one-pass-sift": ("town-val-one-pass", partial(one_pass_table, frontend="sift")),
}


def render(name: str, where: Path) -> str:
    """The markdown of table `name` from docs/results/<name>.json (`where`: the file holding its marker)."""
    if name not in TABLES:
        raise TableError(f"{where}: unknown table marker {name!r}; use one of {sorted(TABLES)}")
    source, formatter = TABLES[name]
    path = RESULTS_DIR / f"{source}.json"
    if not path.is_file():
        raise TableError(f"{where}: table {name!r} needs {path}; copy the eval command's JSON there")
    return formatter(json.loads(path.read_text()))


def documents(root: Path = ROOT) -> list[Path]:
    """The files whose tables are generated: README.md and docs/*.md."""
    return [path for path in [root / "README.md", *sorted((root / "docs").glob("*.md"))] if path.is_file()]


def generated(text: str, where: Path) -> str:
    """`text` with every table block replaced by the table generated from its JSON."""
    return BLOCK.sub(lambda m: m.group(1) + render(m.group("name"), where) + m.group(4), text)


def stale_tables(root: Path = ROOT) -> list[str]:
    """`file: table` for every block that differs from the table its JSON generates."""
    stale = []
    for path in documents(root):
        for match in BLOCK.finditer(path.read_text()):
            if match.group("body") != render(match.group("name"), path):
                stale.append(f"{path.relative_to(root)}: {match.group('name')}")
    return stale


def write_tables(root: Path = ROOT) -> list[Path]:
    """Rewrite every table block from its JSON; returns the files that changed."""
    changed = []
    for path in documents(root):
        text = path.read_text()
        new = generated(text, path)
        if new != text:
            path.write_text(new)
            changed.append(path)
    return changed
