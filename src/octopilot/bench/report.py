"""The study's figures and tables, from a benchmark folder's ``results.jsonl`` and ``suite.json``.

:func:`write_report` reads the records the runner wrote (one flat JSON object per run, see
:mod:`octopilot.bench.runner`) and writes, into the same folder:

- ``report.md`` and ``report.html``: tables of medians per scenario and planner and over all
  scenarios, success rates, the study's medians beside ours for the ``test-zone`` suite, the
  figures, a top view per scenario and links to the 3D views;
- ``figures/box_<metric>_all.png`` (one box per planner, every scenario pooled) and
  ``figures/box_<metric>_by_scenario.png`` (scenarios as columns, planners side by side) for
  time, turn angle, relative length, waypoint distance and map queries, and
  ``figures/success_rate.png``;
- ``figures/top_<scenario>.png`` (every planner's median path in its colour on the map's top view)
  and ``figures/view3d_<scenario>.html`` (interactive, plotly.js once in ``figures/``);
- ``summary.json``: the medians unrounded, for scripts.

Only solved runs enter the medians and box plots; every run counts in the success rate. Turn
angles and waypoint distances are lists per run: their medians and boxes pool every value of the
solved runs. Numbers in the tables are the records' own values (medians rounded to 4
significant digits), so they can be recomputed from the JSONL.
"""

from __future__ import annotations

import html
import json
import math
import os
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import OctopilotError

__all__ = [
    "ReportError",
    "Metric",
    "METRICS",
    "GroupSummary",
    "BenchData",
    "load_run",
    "summarize",
    "median_runs",
    "metric_values",
    "write_report",
    "STUDY_MEDIANS",
]

RESULTS = "results.jsonl"
SUITE_JSON = "suite.json"
FIGURES = "figures"
ALL = "all"  # the scenario name of the rows pooled over every scenario


class ReportError(OctopilotError):
    """A benchmark folder cannot be reported on (missing, empty, malformed records)."""


@dataclass(frozen=True)
class Metric:
    """A figure of the study: record key, title and unit; ``pooled`` for list-valued keys."""

    key: str
    title: str
    unit: str
    pooled: bool = False
    log: bool = False

    @property
    def label(self) -> str:
        return f"{self.title} ({self.unit})" if self.unit else self.title


#: the study's metrics, each with its box plots
METRICS: tuple[Metric, ...] = (
    Metric("time_s", "planning time", "s", log=True),
    Metric("turn_angles_deg", "turn angle", "deg", pooled=True),
    Metric("rel_length", "relative length", ""),
    Metric("waypoint_dists", "waypoint distance", "m", pooled=True),
    Metric("map_queries", "map queries", "", log=True),
)
#: further medians in the tables (no figures)
_EXTRA = (
    Metric("length", "length", "m"),
    Metric("min_clearance", "min. clearance", "m"),
    Metric("iterations", "iterations", ""),
)
_TABLE_METRICS = (METRICS[0], METRICS[2], _EXTRA[0], METRICS[1], METRICS[3], METRICS[4],
                  _EXTRA[1], _EXTRA[2])

#: medians the seed study reported for the test zone (TEST_ZONE.md): scenario -> planner ->
#: (time s, relative length, octomap checks or None); its laptop, Python 2 and ROS
STUDY_MEDIANS: dict[str, dict[str, tuple[float, float, float | None]]] = {
    "A": {"A*": (0.42, 0.029, None), "RRT* opt.": (2.54, 0.000, 15226),
          "RRT*": (2.64, 0.011, None)},
    "B": {"A*": (4.52, 0.508, None), "RRT* opt.": (2.41, 0.882, 15048),
          "RRT*": (2.45, 1.305, None)},
    "C": {"A*": (5.32, 0.083, None), "RRT* opt.": (2.64, 0.007, 13561),
          "RRT*": (2.64, 0.021, None)},
    "D": {"A*": (0.76, 0.248, None), "RRT* opt.": (2.67, 0.231, 23779),
          "RRT*": (2.49, 1.197, None)},
    "E": {"A*": (5.35, 0.616, None), "RRT* opt.": (3.31, 0.802, 22459),
          "RRT*": (5.75, 0.805, None)},
    "F": {"A*": (7.85, 0.188, None), "RRT* opt.": (3.23, 0.196, 34125),
          "RRT*": (3.03, 0.249, None)},
}
#: our planner (registry name) that stands for each planner of the study
_STUDY_COUNTERPART = {"A*": "astar", "RRT*": "rrtstar", "RRT* opt.": "rrtstar-opt"}


# -- reading ------------------------------------------------------------------------------------

@dataclass(frozen=True)
class BenchData:
    """A benchmark folder read in: the resolved suite, the records and their planner labels."""

    run_dir: Path
    suite: Mapping[str, Any]
    records: tuple[Mapping[str, Any], ...]
    labels: tuple[str, ...]  # per record: planner label (name, plus options when ambiguous)
    planners: tuple[str, ...]  # labels in suite order
    scenarios: tuple[str, ...]  # scenario ids in suite order
    notes: tuple[str, ...] = ()

    @property
    def name(self) -> str:
        return str(self.suite.get("name") or (self.records[0].get("suite") if self.records
                                              else "") or "benchmark")

    def scenario_info(self, sid: str) -> Mapping[str, Any]:
        for s in self.suite.get("scenarios") or ():
            if isinstance(s, Mapping) and str(s.get("id")) == sid:
                return s
        return {}


# -- the record contract: what the report reads, checked once as the folder is read -----------

#: largest magnitude a number may have: no measure of a study comes near it, and below it
#: squares (lengths, the views' transforms) and sums of two stay finite; matplotlib fails on
#: path coordinates near 1e200
_MAX_ABS = 1e150
_POINT = "[x, y, z] (3 finite numbers)"

#: a check: ``None`` when the value is fine, else (where in it, what was expected, what is there)
_Check = Callable[[Any], tuple[str, str, Any] | None]


def _shown(v: Any) -> str:
    """A value as the file spells it (``NaN``, ``true``), with its JSON type, cut short."""
    text = json.dumps(v)
    if len(text) > 40:
        text = text[:37] + "..."
    if v is None or type(v) in (int, float):
        return text
    kinds = {bool: "the boolean", str: "the string", list: "a list", dict: "an object"}
    return f"{kinds.get(type(v), 'the value')} {text}"


def _is_number(v: Any) -> bool:
    # JSON true and false are Python ints: not numbers here. The bound also refuses NaN and
    # infinities, and compares an integer past float's range without converting it.
    return isinstance(v, int | float) and not isinstance(v, bool) and abs(v) <= _MAX_ABS


def _number(v: Any) -> tuple[str, str, Any] | None:
    if _is_number(v):
        return None
    if (isinstance(v, int) and not isinstance(v, bool)) or (isinstance(v, float)
                                                            and math.isfinite(v)):
        return "", "a number of magnitude at most 1e150", v
    return "", "a finite number", v


def _integer(v: Any) -> tuple[str, str, Any] | None:
    return None if isinstance(v, int) and not isinstance(v, bool) else ("", "an integer", v)


def _string(v: Any) -> tuple[str, str, Any] | None:
    return None if isinstance(v, str) else ("", "a string", v)


def _name(v: Any) -> tuple[str, str, Any] | None:
    return None if isinstance(v, str) and v.strip() else ("", "a non-empty string", v)


def _object(v: Any) -> tuple[str, str, Any] | None:
    return None if isinstance(v, dict) else ("", "a JSON object", v)


def _items(v: Any, expected: str, item: _Check, size: int | None = None
           ) -> tuple[str, str, Any] | None:
    """``v`` is a list (of ``size`` items when given) whose every item passes ``item``."""
    if not isinstance(v, list) or (size is not None and len(v) != size):
        return "", expected, v
    for j, x in enumerate(v):
        bad = item(x)
        if bad is not None:
            return f"[{j}]{bad[0]}", bad[1], bad[2]
    return None


def _numbers(v: Any) -> tuple[str, str, Any] | None:
    return _items(v, "a list of finite numbers", _number)


def _point(v: Any) -> tuple[str, str, Any] | None:
    return _items(v, _POINT, _number, 3)


def _path(v: Any) -> tuple[str, str, Any] | None:
    return _items(v, f"a list of points {_POINT}", _point)


def _bounds(v: Any) -> tuple[str, str, Any] | None:
    return _items(v, "6 finite numbers xmin, xmax, ymin, ymax, zmin, zmax", _number, 6)


def _objects(v: Any) -> tuple[str, str, Any] | None:
    return _items(v, "a list of JSON objects", _object)


#: every field of a record the report reads, as the runner writes it (``RECORD_KEYS``); ``seed``
#: is not read. Only ``_REQUIRED`` must be there: the others may be absent or null (a failed run
#: has null metrics and an empty path; hand-written records may hold less).
_RECORD_FIELDS: dict[str, _Check] = {
    "scenario": _name, "planner": _name, "status": _name,
    "suite": _string, "options": _object, "run": _integer, "message": _string,
    **{m.key: _numbers if m.pooled else _number for m in (*METRICS, *_EXTRA)},
    "straight": _number, "path": _path, "start": _point, "goal": _point, "radius": _number,
    "octopilot_version": _string, "machine": _object, "timestamp": _string,
}
_REQUIRED = ("scenario", "planner", "status")
#: the fields of ``suite.json`` the report reads (all optional), of its scenarios and planners
_SUITE_FIELDS: dict[str, _Check] = {
    "name": _string, "map": _string, "unknown": _string, "radius": _number, "seed": _integer,
    "bounds": _bounds, "scenarios": _objects, "planners": _objects, "engines": _objects,
}
_SUITE_ITEMS: tuple[tuple[str, str, dict[str, _Check]], ...] = (
    ("scenarios", "id", {"id": _name, "start": _point, "goal": _point, "bounds": _bounds,
                         "description": _string}),
    ("planners", "name", {"name": _name}),
)


def engine_text(e: Mapping[str, Any]) -> str:
    """``ray on 2 workers (local instance)``, ``2 local processes``, ``one process``."""
    name, n = str(e.get("name", "?")), e.get("workers", "?")
    if name == "ray":
        where = e.get("address", "local")
        return f"Ray on {n} workers ({'a local instance' if where == 'local' else where})"
    if name == "processes":
        return f"{n} local processes"
    return "one process"


def _check_fields(obj: Mapping[str, Any], checks: Mapping[str, _Check], where: str,
                  required: Sequence[str] = (), prefix: str = "") -> None:
    """Raise :class:`ReportError` naming the first field of ``obj`` that fails its check."""
    for key, check in checks.items():
        v = obj.get(key)
        if v is None and key not in required:
            continue
        bad = check(v)
        if bad is not None:
            at, expected, got = bad
            null = " or null" if not at and key not in required else ""
            raise ReportError(f"{where}: {prefix}{key}{at} must be {expected}{null}, "
                              f"got {_shown(got)}")


def _check_record(rec: Mapping[str, Any], where: str) -> None:
    missing = [k for k in _REQUIRED if k not in rec]
    if missing:
        raise ReportError(f"{where} lacks {', '.join(missing)}")
    _check_fields(rec, _RECORD_FIELDS, where, _REQUIRED)


def _check_suite(suite: Mapping[str, Any], where: str) -> None:
    _check_fields(suite, _SUITE_FIELDS, where)
    for key, ident, checks in _SUITE_ITEMS:
        for j, item in enumerate(suite.get(key) or ()):
            _check_fields(item, checks, where, (ident,), f"{key}[{j}].")


def _options_text(options: Any) -> str:
    if not isinstance(options, Mapping) or not options:
        return ""
    return ", ".join(f"{k}={options[k]}" for k in sorted(options))


def load_run(run_dir: str | os.PathLike[str]) -> BenchData:
    """Read ``run_dir/results.jsonl`` (and ``suite.json`` when present).

    Raises
    ------
    ReportError
        The folder or its results are missing or hold no record; a line is not a JSON object;
        a record lacks ``scenario``, ``planner`` or ``status``; or a field the report reads,
        in a record or in ``suite.json``, has the wrong type (``"time_s": "fast"``, a path
        that is not a list of points), is not finite (``NaN``) or is past ``1e150``. The
        message names the file, the record and the field, what it holds and what was expected.
    """
    from .runner import BenchError, read_results

    d = Path(run_dir)
    if not d.exists():
        raise ReportError(f"benchmark folder {d} does not exist")
    if not d.is_dir():
        raise ReportError(f"{d} is not a folder (give the folder octopilot bench wrote)")
    res = d / RESULTS
    if not res.is_file():
        raise ReportError(f"{d} holds no {RESULTS} (run octopilot bench SUITE -o {d} first)")
    notes = []
    try:
        records = read_results(res)
    except BenchError as exc:  # a line that is not a JSON object
        raise ReportError(str(exc)) from None
    except (ValueError, RecursionError) as exc:  # an integer past json's digit limit, nesting
        raise ReportError(f"{res}: not a results file ({exc})") from None
    raw = res.read_bytes()
    if raw and not raw.endswith(b"\n"):
        notes.append(f"The last line of {RESULTS} was incomplete (a run killed while writing) "
                     f"and is left out.")
    if not records:
        raise ReportError(f"{res} holds no records")
    for i, r in enumerate(records, 1):
        _check_record(r, f"{res}: record {i}")

    suite: dict[str, Any] = {}
    sj = d / SUITE_JSON
    if sj.is_file():
        try:
            suite = json.loads(sj.read_text(encoding="utf-8"))
        except (OSError, ValueError, RecursionError) as exc:
            raise ReportError(f"{sj}: not a suite JSON ({exc})") from None
        if not isinstance(suite, dict):
            raise ReportError(f"{sj}: must be a suite JSON object, got {_shown(suite)}")
        _check_suite(suite, str(sj))
    else:
        notes.append(f"No {SUITE_JSON} in the folder: no scenario details and no map views.")

    # a planner run with two option sets is two planners of the study: label them apart
    opts_by_name: dict[str, set[str]] = {}
    for r in records:
        opts_by_name.setdefault(str(r["planner"]), set()).add(
            json.dumps(r.get("options") or {}, sort_keys=True, default=str))
    labels = []
    for r in records:
        name = str(r["planner"])
        if len(opts_by_name[name]) > 1:
            name = f"{name} ({_options_text(r.get('options')) or 'defaults'})"
        labels.append(name)

    suite_planners = [str(p.get("name")) for p in suite.get("planners") or ()
                      if isinstance(p, Mapping)]
    order = {n: i for i, n in enumerate(suite_planners)}
    seen = list(dict.fromkeys(labels))
    planners = sorted(seen, key=lambda lab: (order.get(lab.split(" (")[0], len(order)),
                                             seen.index(lab)))
    suite_ids = [str(s.get("id")) for s in suite.get("scenarios") or ()
                 if isinstance(s, Mapping)]
    rec_ids = list(dict.fromkeys(str(r["scenario"]) for r in records))
    scenarios = [s for s in suite_ids if s in rec_ids] + [s for s in rec_ids
                                                          if s not in suite_ids]
    return BenchData(run_dir=d, suite=suite, records=tuple(records), labels=tuple(labels),
                     planners=tuple(planners), scenarios=tuple(scenarios), notes=tuple(notes))


# -- numbers --------------------------------------------------------------------------------------

def _solved(r: Mapping[str, Any]) -> bool:
    return r.get("status") == "solved"


def metric_values(records: Sequence[Mapping[str, Any]], key: str) -> np.ndarray:
    """Finite values of ``key`` over the solved ``records`` (lists pooled), float64."""
    vals: list[float] = []
    for r in records:
        if not _solved(r):
            continue
        v = r.get(key)
        if v is None:
            continue
        if isinstance(v, list | tuple):
            vals.extend(float(x) for x in v if x is not None)
        else:
            vals.append(float(v))
    arr = np.asarray(vals, dtype=np.float64)
    return arr[np.isfinite(arr)]


@dataclass(frozen=True)
class GroupSummary:
    """Runs of one planner on one scenario (or on all, ``scenario == "all"``)."""

    scenario: str
    planner: str
    runs: int
    solved: int
    medians: Mapping[str, float | None] = field(default_factory=dict)
    statuses: Mapping[str, int] = field(default_factory=dict)

    @property
    def success_rate(self) -> float:
        return self.solved / self.runs if self.runs else 0.0

    def to_dict(self) -> dict[str, Any]:
        return {"scenario": self.scenario, "planner": self.planner, "runs": self.runs,
                "solved": self.solved, "success_rate": self.success_rate,
                "medians": dict(self.medians), "statuses": dict(self.statuses)}


def _groups(data: BenchData) -> dict[tuple[str, str], list[Mapping[str, Any]]]:
    g: dict[tuple[str, str], list[Mapping[str, Any]]] = {}
    for r, lab in zip(data.records, data.labels, strict=True):
        g.setdefault((str(r["scenario"]), lab), []).append(r)
        g.setdefault((ALL, lab), []).append(r)
    return g


def summarize(data: BenchData) -> list[GroupSummary]:
    """One :class:`GroupSummary` per (scenario, planner) present, then one per planner over all."""
    groups = _groups(data)
    out = []
    for sid in (*data.scenarios, ALL):
        for lab in data.planners:
            recs = groups.get((sid, lab))
            if not recs:
                continue
            med: dict[str, float | None] = {}
            for m in _TABLE_METRICS:
                v = metric_values(recs, m.key)
                med[m.key] = float(np.median(v)) if len(v) else None
            statuses: dict[str, int] = {}
            for r in recs:
                statuses[str(r["status"])] = statuses.get(str(r["status"]), 0) + 1
            out.append(GroupSummary(scenario=sid, planner=lab, runs=len(recs),
                                    solved=statuses.get("solved", 0), medians=med,
                                    statuses=statuses))
    return out


def median_runs(data: BenchData) -> dict[tuple[str, str], Mapping[str, Any]]:
    """The run of median length of every (scenario, planner) with a solved run.

    With an even number of solved runs the shorter of the two middle ones is taken, so the
    path drawn is always one a planner really produced.
    """
    groups = _groups(data)
    out = {}
    for (sid, lab), recs in groups.items():
        if sid == ALL:
            continue
        ok = [r for r in recs if _solved(r) and r.get("length") is not None
              and len(r.get("path") or ()) >= 2]
        if ok:
            ok.sort(key=lambda r: (float(r["length"]), int(r.get("run") or 0)))
            out[(sid, lab)] = ok[(len(ok) - 1) // 2]
    return out


def _fmt(v: float | None) -> str:
    """Table number for people: integers as they are, others to 4 significant digits, no
    exponents; rounding noise (a turn of 3.5e-14 deg, a length of 2.2e-16) is 0.

    Examples
    --------
    >>> [_fmt(x) for x in (3.479e-14, 2.22e-16, -1e-12, 0.000123, 0.4739, 12.3456, 1234.56, 7.0)]
    ['0', '0', '0', '0.000123', '0.4739', '12.35', '1234.6', '7']
    """
    if v is None or not math.isfinite(v):
        return "–"
    if abs(v) < 1e-9:  # a float's rounding noise around zero
        return "0"
    if float(v).is_integer() and abs(v) < 1e12:
        return str(int(v))
    if abs(v) >= 1000:
        return f"{v:.1f}"
    if abs(v) < 1e-3:  # 4 significant digits, spelled out
        digits = 3 - math.floor(math.log10(abs(v)))
        return f"{v:.{digits}f}".rstrip("0").rstrip(".")
    return f"{v:.4g}"


def _pct(s: GroupSummary) -> str:
    return f"{s.solved}/{s.runs} ({100 * s.success_rate:.0f}%)"


# -- documents: one list of blocks, rendered as Markdown and as HTML ---------------------------

@dataclass
class _Doc:
    blocks: list[tuple[str, Any]] = field(default_factory=list)

    def h(self, level: int, text: str) -> None:
        self.blocks.append(("h", (level, text)))

    def p(self, text: str) -> None:
        self.blocks.append(("p", text))

    def table(self, header: Sequence[str], rows: Sequence[Sequence[str]]) -> None:
        self.blocks.append(("table", (list(header), [list(r) for r in rows])))

    def img(self, src: str, alt: str) -> None:
        self.blocks.append(("img", (src, alt)))

    def links(self, items: Sequence[tuple[str, str]]) -> None:
        self.blocks.append(("links", list(items)))

    def bullets(self, items: Sequence[str]) -> None:
        self.blocks.append(("ul", list(items)))

    def markdown(self) -> str:
        out: list[str] = []
        for kind, b in self.blocks:
            if kind == "h":
                out.append("#" * b[0] + " " + b[1])
            elif kind == "p":
                out.append(b)
            elif kind == "table":
                header, rows = b
                out.append("| " + " | ".join(header) + " |")
                out.append("|" + "|".join(" --- " for _ in header) + "|")
                out.extend("| " + " | ".join(c.replace("|", "\\|") for c in r) + " |"
                           for r in rows)
            elif kind == "img":
                out.append(f"![{b[1]}]({b[0]})")
            elif kind == "links":
                out.append(" · ".join(f"[{t}]({href})" for href, t in b))
            elif kind == "ul":
                out.extend(f"- {item}" for item in b)
            out.append("")
        return "\n".join(out)

    def html(self, title: str) -> str:
        e = html.escape
        out = ["<!DOCTYPE html>", "<html><head><meta charset=\"utf-8\">",
               f"<title>{e(title)}</title>",
               "<style>body{font-family:sans-serif;max-width:1200px;margin:2em auto;padding:0 1em}"
               "table{border-collapse:collapse;margin:1em 0}td,th{border:1px solid #bbb;"
               "padding:3px 8px;text-align:right}th{background:#eee}td:first-child,"
               "td:nth-child(2){text-align:left}img{max-width:100%}</style>",
               "</head><body>"]
        for kind, b in self.blocks:
            if kind == "h":
                out.append(f"<h{b[0]}>{e(b[1])}</h{b[0]}>")
            elif kind == "p":
                out.append(f"<p>{e(b)}</p>")
            elif kind == "table":
                header, rows = b
                out.append("<table><tr>" + "".join(f"<th>{e(c)}</th>" for c in header) + "</tr>")
                out.extend("<tr>" + "".join(f"<td>{e(c)}</td>" for c in r) + "</tr>"
                           for r in rows)
                out.append("</table>")
            elif kind == "img":
                out.append(f"<p><img src=\"{e(b[0])}\" alt=\"{e(b[1])}\"></p>")
            elif kind == "links":
                out.append("<p>" + " · ".join(f"<a href=\"{e(href)}\">{e(t)}</a>"
                                              for href, t in b) + "</p>")
            elif kind == "ul":
                out.append("<ul>" + "".join(f"<li>{e(i)}</li>" for i in b) + "</ul>")
        out.append("</body></html>")
        return "\n".join(out) + "\n"


# -- figures --------------------------------------------------------------------------------------

def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name) or "_"


def _box_figures(data: BenchData, fig_dir: Path, colors: Mapping[str, str]) -> list[Path]:
    from matplotlib.figure import Figure
    from matplotlib.patches import Patch

    groups = _groups(data)
    written = []
    for m in METRICS:
        # all scenarios pooled, one box per planner
        fig = Figure(figsize=(max(5.0, 1.2 * len(data.planners) + 2), 4.2), layout="constrained")
        ax = fig.add_subplot()
        vals = [metric_values(groups.get((ALL, lab), []), m.key) for lab in data.planners]
        _boxes(ax, vals, list(range(len(vals))), 0.6, [colors[lab] for lab in data.planners])
        ax.set_xticks(range(len(vals)), [f"{lab}\n(n={len(v)})" for lab, v in
                                         zip(data.planners, vals, strict=True)])
        ax.set_xlim(-0.6, len(vals) - 0.4)
        _style(ax, m, vals, f"{m.title}: all scenarios")
        out = fig_dir / f"box_{m.key}_all.png"
        fig.savefig(out, dpi=120)
        written.append(out)

        # scenario as column, planners side by side
        n_p = len(data.planners)
        w = 0.8 / max(n_p, 1)
        fig = Figure(figsize=(max(6.0, 1.1 * len(data.scenarios) * max(1, n_p) * 0.45 + 2), 4.5),
                     layout="constrained")
        ax = fig.add_subplot()
        all_vals = []
        for j, lab in enumerate(data.planners):
            v = [metric_values(groups.get((sid, lab), []), m.key) for sid in data.scenarios]
            pos = [i + (j - (n_p - 1) / 2) * w for i in range(len(data.scenarios))]
            _boxes(ax, v, pos, w * 0.85, [colors[lab]] * len(v))
            all_vals.extend(v)
        ax.set_xticks(range(len(data.scenarios)), list(data.scenarios))
        ax.set_xlim(-0.5, len(data.scenarios) - 0.5)
        ax.set_xlabel("scenario")
        _style(ax, m, all_vals, f"{m.title} per scenario")
        ax.legend(handles=[Patch(facecolor=colors[lab], label=lab) for lab in data.planners],
                  fontsize="small", loc="best")
        out = fig_dir / f"box_{m.key}_by_scenario.png"
        fig.savefig(out, dpi=120)
        written.append(out)
    return written


def _boxes(ax: Any, vals: list[np.ndarray], pos: list[float], width: float,
           cols: list[str]) -> None:
    keep = [i for i, v in enumerate(vals) if len(v)]  # a planner that never solved: no box
    if not keep:
        return
    bp = ax.boxplot([vals[i] for i in keep], positions=[pos[i] for i in keep], widths=width,
                    patch_artist=True, manage_ticks=False,
                    medianprops={"color": "black"}, flierprops={"markersize": 3})
    for patch, i in zip(bp["boxes"], keep, strict=True):
        patch.set_facecolor(cols[i])
        patch.set_alpha(0.8)
        if len(vals[i]) <= 20:  # few runs (A* runs once): show them, a box alone hides them
            ax.plot(np.full(len(vals[i]), pos[i]), vals[i], "o", color=cols[i], mec="black",
                    ms=5, zorder=3)


def _style(ax: Any, m: Metric, vals: list[np.ndarray], title: str) -> None:
    flat = np.concatenate([v for v in vals if len(v)]) if any(len(v) for v in vals) else None
    if m.log and flat is not None and flat.min() > 0 and flat.max() > 30 * flat.min():
        ax.set_yscale("log")  # grid and sampling planners differ by orders of magnitude
    ax.set_ylabel(m.label)
    ax.set_title(title)
    ax.grid(axis="y", alpha=0.3)


def _success_figure(summaries: list[GroupSummary], data: BenchData, fig_dir: Path,
                    colors: Mapping[str, str]) -> Path:
    from matplotlib.figure import Figure

    cols = [*data.scenarios, ALL]
    by = {(s.scenario, s.planner): s for s in summaries}
    n_p = len(data.planners)
    w = 0.8 / max(n_p, 1)
    fig = Figure(figsize=(max(6.0, 0.5 * len(cols) * max(1, n_p) + 2), 4.0),
                 layout="constrained")
    ax = fig.add_subplot()
    for j, lab in enumerate(data.planners):
        xs, ys = [], []
        for i, sid in enumerate(cols):
            s = by.get((sid, lab))
            if s is not None:
                xs.append(i + (j - (n_p - 1) / 2) * w)
                ys.append(100 * s.success_rate)
        ax.bar(xs, ys, width=w * 0.9, color=colors[lab], label=lab)
    ax.set_xticks(range(len(cols)), cols)
    ax.set_ylim(0, 105)
    ax.set_ylabel("solved runs (%)")
    ax.set_xlabel("scenario")
    ax.set_title("success rate")
    ax.grid(axis="y", alpha=0.3)
    ax.legend(fontsize="small", loc="lower right")
    out = fig_dir / "success_rate.png"
    fig.savefig(out, dpi=120)
    return out


def _scenario_maps(data: BenchData) -> tuple[dict[str, Any], list[str]]:
    """The map of each scenario (on its bounds), loaded once per distinct bounds."""
    from .._validate import as_bounds
    from ..occupancy import OccupancyMap

    path = data.suite.get("map")
    if not path:
        return {}, ["suite.json names no map: no top or 3D views."] if data.suite else []
    p = Path(str(path))
    if not p.is_file():
        return {}, [f"The suite's map {p} is missing: no top or 3D views."]
    unknown = str(data.suite.get("unknown") or "free")
    cache: dict[tuple[float, ...] | None, Any] = {}
    out: dict[str, Any] = {}
    notes: list[str] = []
    for sid in data.scenarios:
        b = data.scenario_info(sid).get("bounds") or data.suite.get("bounds")
        key = tuple(float(v) for v in b) if b else None
        if key not in cache:
            try:
                cache[key] = OccupancyMap.load(p, bounds=as_bounds(b) if b else None,
                                               unknown=unknown)
            except OctopilotError as exc:
                notes.append(f"Map {p} could not be read for scenario {sid} ({exc}).")
                cache[key] = None
        if cache[key] is not None:
            out[sid] = cache[key]
    return out, notes


# -- the report -----------------------------------------------------------------------------------

def _median_table(summaries: list[GroupSummary], scenario_rows: bool) -> tuple[list, list]:
    header = (["scenario"] if scenario_rows else []) + ["planner", "solved"] + [
        m.label for m in _TABLE_METRICS]
    rows = []
    for s in summaries:
        if (s.scenario == ALL) == scenario_rows:
            continue
        rows.append(([s.scenario] if scenario_rows else []) + [s.planner, _pct(s)] + [
            _fmt(s.medians.get(m.key)) for m in _TABLE_METRICS])
    return header, rows


def _study_rows(summaries: list[GroupSummary], data: BenchData) -> list[list[str]]:
    by = {(s.scenario, s.planner): s for s in summaries}
    rows = []
    for sid in data.scenarios:
        study = STUDY_MEDIANS.get(sid)
        if not study:
            continue
        for sname, (t, rel, checks) in study.items():
            ours = _STUDY_COUNTERPART[sname]
            lab = next((p for p in data.planners if p == ours or p.startswith(ours + " (")),
                       None)
            s = by.get((sid, lab)) if lab else None
            if s is None:
                continue
            rows.append([sid, sname, lab or "", _fmt(t), _fmt(s.medians.get("time_s")),
                         f"{rel:.3f}", _fmt(s.medians.get("rel_length")),
                         f"{int(checks)}" if checks is not None else "–",
                         _fmt(s.medians.get("map_queries")), _pct(s)])
    return rows


def write_report(run_dir: str | os.PathLike[str], *, views: bool = True) -> Path:
    """Write ``report.md``, ``report.html``, the figures and ``summary.json`` into ``run_dir``.

    Parameters
    ----------
    run_dir : path
        A folder written by ``octopilot bench`` (``results.jsonl``, ``suite.json``).
    views : bool
        Also draw the top view and the 3D view of every scenario (needs the suite's map).

    Returns
    -------
    Path
        ``run_dir/report.md``.

    Raises
    ------
    ReportError
        Missing folder, no records, malformed records.
    PlotDependencyError
        matplotlib or plotly is not installed (``pip install octopilot[plot]``).
    """
    from .. import viz

    viz.require_plotting("png")
    if views:
        viz.require_plotting("html")
    data = load_run(run_dir)
    d = data.run_dir
    fig_dir = d / FIGURES
    fig_dir.mkdir(exist_ok=True)
    colors = viz.planner_colors(list(data.planners))
    summaries = summarize(data)
    notes = list(data.notes)

    doc = _Doc()
    doc.h(1, f"Benchmark report: {data.name}")
    rec0 = data.records[0]
    machine = rec0.get("machine") if isinstance(rec0.get("machine"), Mapping) else {}
    hosts = sorted({str((r.get("machine") or {}).get("hostname", "?")) for r in data.records
                    if isinstance(r.get("machine"), Mapping)})
    stamps = sorted(str(r["timestamp"]) for r in data.records if r.get("timestamp"))
    versions = sorted({str(r.get("octopilot_version")) for r in data.records
                       if r.get("octopilot_version")})
    radius = data.suite.get("radius", rec0.get("radius"))
    facts = [
        f"{len(data.records)} runs: {len(data.planners)} planners "
        f"({', '.join(data.planners)}) on {len(data.scenarios)} scenarios "
        f"({', '.join(data.scenarios)}).",
        f"Vehicle radius {radius} m; unknown space counts as "
        f"{data.suite.get('unknown', 'free')}; map {data.suite.get('map', 'not recorded')}.",
    ]
    if machine:
        facts.append(f"Machine: {machine.get('cpu', '?')}, {machine.get('cores', '?')} cores, "
                     f"Python {machine.get('python', '?')}, {machine.get('platform', '?')}"
                     + (f" (hosts: {', '.join(hosts)})" if len(hosts) > 1 else
                        f" (host {hosts[0]})" if hosts else "") + ".")
    engines = [e for e in data.suite.get("engines", []) if isinstance(e, Mapping)]
    if engines:
        facts.append("Run by " + "; then ".join(engine_text(e) for e in engines) + ".")
    if versions:
        facts.append(f"octopilot {', '.join(versions)}.")
    if stamps:
        facts.append(f"Runs from {stamps[0]} to {stamps[-1]}.")
    if data.suite.get("seed") is not None:
        facts.append(f"Base seed {data.suite['seed']}.")
    doc.bullets(facts)
    doc.p("Medians are over the solved runs only (turn angles and waypoint distances pool every "
          "value of those runs); 'solved' counts every run. Time includes post-processing and "
          "verification; relative length = length / straight line - 1; map queries are the "
          "point and segment collision queries the planner made.")

    doc.h(2, "Medians per scenario")
    doc.table(*_median_table(summaries, True))
    doc.h(2, "Medians over all scenarios")
    doc.table(*_median_table(summaries, False))

    if data.name == "test-zone":
        rows = _study_rows(summaries, data)
        if rows:
            doc.h(2, "Test zone: the study's medians beside ours")
            doc.p("The study's figures are from its laptop (Intel i7-4702MQ, Python 2, ROS) and "
                  "its octomap; its 'checks' are octomap API calls (A*: 518 to 3,939 per "
                  "scenario), ours are collision queries on the grid. Ours: "
                  + ", ".join(f"{k} = {v}" for k, v in _STUDY_COUNTERPART.items()) + ".")
            doc.table(["scenario", "study planner", "ours", "study time s", "our time s",
                       "study rel. length", "our rel. length", "study checks",
                       "our map queries", "our solved"], rows)

    doc.h(2, "Success rate")
    cols = [*data.scenarios, ALL]
    by = {(s.scenario, s.planner): s for s in summaries}
    doc.table(["planner", *cols], [[lab, *[_pct(by[(c, lab)]) if (c, lab) in by else "–"
                                           for c in cols]] for lab in data.planners])
    doc.img(f"{FIGURES}/{_success_figure(summaries, data, fig_dir, colors).name}", "success rate")

    doc.h(2, "Figures")
    figs = _box_figures(data, fig_dir, colors)
    for m in METRICS:
        doc.h(3, m.label)
        for f in figs:
            if f.name in (f"box_{m.key}_all.png", f"box_{m.key}_by_scenario.png"):
                doc.img(f"{FIGURES}/{f.name}", f"{m.title} box plot")

    doc.h(2, "Scenarios")
    maps, map_notes = _scenario_maps(data) if views else ({}, [])
    notes.extend(map_notes)
    medians = median_runs(data)
    for sid in data.scenarios:
        info = data.scenario_info(sid)
        rec = next(r for r in data.records if str(r["scenario"]) == sid)
        start, goal = info.get("start", rec.get("start")), info.get("goal", rec.get("goal"))
        doc.h(3, f"Scenario {sid}" + (f": {info['description']}" if info.get("description")
                                      else ""))
        doc.p(f"Start {start}, goal {goal}" + (
            f", straight line {rec['straight']:.3f} m." if rec.get("straight") else "."))
        paths = {lab: np.asarray(medians[(sid, lab)]["path"], dtype=np.float64)
                 for lab in data.planners if (sid, lab) in medians}
        if paths:
            doc.p("Median-length path of each planner: " + "; ".join(
                f"{lab} run {medians[(sid, lab)].get('run')} "
                f"({float(medians[(sid, lab)]['length']):.3f} m)" for lab in paths) + ".")
        occ = maps.get(sid)
        if occ is None:
            continue
        title = f"scenario {sid}: median path per planner"
        top = viz.plot_top_view(occ, paths, start, goal, fig_dir / f"top_{_safe(sid)}.png",
                                title=title, colors=colors)
        view = viz.plot_3d_html(occ, paths, start, goal, fig_dir / f"view3d_{_safe(sid)}.html",
                                title=title, colors=colors, include_plotlyjs="directory")
        doc.img(f"{FIGURES}/{top.name}", f"top view of scenario {sid}")
        doc.links([(f"{FIGURES}/{view.name}", f"3D view of scenario {sid} (interactive)")])

    failed = [(r, lab) for r, lab in zip(data.records, data.labels, strict=True)
              if not _solved(r)]
    if failed:
        doc.h(2, f"Runs without a path ({len(failed)})")
        shown = failed[:100]
        doc.table(["scenario", "planner", "run", "status", "time s", "message"],
                  [[str(r["scenario"]), lab, str(r.get("run", "")), str(r["status"]),
                    _fmt(r.get("time_s")), str(r.get("message") or "")[:160]]
                   for r, lab in shown])
        if len(failed) > len(shown):
            doc.p(f"... and {len(failed) - len(shown)} more (see {RESULTS}).")
    if notes:
        doc.h(2, "Notes")
        doc.bullets(notes)

    summary = {"suite": data.name, "runs": len(data.records),
               "groups": [s.to_dict() for s in summaries]}
    _write_text(d / "summary.json", json.dumps(summary, indent=1, allow_nan=False) + "\n")
    _write_text(d / "report.html", doc.html(f"Benchmark report: {data.name}"))
    return _write_text(d / "report.md", doc.markdown())


def _write_text(path: Path, text: str) -> Path:
    tmp = path.with_name(path.name + ".part")
    tmp.write_text(text, encoding="utf-8")
    os.replace(tmp, path)
    return path
