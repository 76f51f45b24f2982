"""Numbers the README and the results pages quote, read back from the committed JSON they come from.

Each claim is the exact text a page prints, rebuilt from its JSON: a re-run
that moves a number, or an edit of the page, makes the two disagree here.
Catches a stale quotation (as the README's "0.0095x PID" was, where the
campaign's JSON says 0.0055 [0.0042, 0.0069]).
"""

import json
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _json(path):
    return json.loads((ROOT / path).read_text())


def _paired(controller, fmt):
    p = _json("results/campaign/campaign.json")["paired"]["matched"]["arc_vs_tuned"][controller]
    return fmt.format(p["ratio"], *p["ratio_ci"])


def _engine_row(batch, label):
    e = _json("results/benchmark/engine.json")["engine"][batch]
    r, d, us = e["rk4"], e["default"], e["us_per_lane_rhs"]
    return (f"| {label} | {r['wall_s']:.1f} | {d['wall_s']:.1f} | {d['speedup_vs_rk4']:.2f}× | "
            f"{e['ceiling_vs_rk4']:.1f}× | {d['lane_efficiency']:.2f} | {us['default']:.2f} ({us['rk4']:.2f}) |")


def _tuning_step():
    e = _json("results/benchmark/engine.json")["engine"]["tuning_step"]
    f = e["forward"]
    return (f"| one forward-mode tuning step, {e['cases']} cases × {e['t_final']:g} s | {f['rk4']['median_s']:.1f} | "
            f"{f['default']['median_s']:.1f} | {f['speedup_default_vs_rk4']:.2f}× |")


def _robustness(c):
    return _json("results/robustness/robustness.json")["scenarios"]["matched"]["controllers"][c]


def _um(v):
    return f"{1e6 * v:.1f}"


def _robustness_row(c, label):
    """The matched study's table row of controller c (docs/results/robustness.md)."""
    d = _robustness(c)
    rc, wc = d["diverged_recheck"], d["worst_case"]
    return (f"| {label} | {_um(d['rms_e']['p50'])} | {_um(d['rms_e']['p95'])} | {_um(d['rms_e']['max'])} | "
            f"{_um(d['max_e']['p95'])} | {1e3 * d['max_u']['p95']:.1f} | {d['force_limited']} | {rc['n']} | "
            f"{rc['runaway']} | {rc['force_limited_max_steps']} | {rc['rechecked']} | {rc['still_diverged']} | "
            f"{rc['max_steps_at_reference']} | {_um(wc['rms_e'])} | {wc['ratio_to_random']:.2f} | {d['wall_s']:.0f} |")


def _theorem1a_row(c, label):
    t = _robustness(c)["theorem1a"]
    return (f"| {label} | {t['n_clean']} | {t['worst_clean_ratio']:.4f} | {t['n_over']} | {t['still_violated']} | "
            f"{t['excluded']['force_limited']} | {t['excluded']['failed']} |")


ROBUSTNESS_LABELS = {"arc": "ARC", "drc": "DRC", "ac": "AC", "nominal": "nominal", "pid": "PID"}

CLAIMS = {
    **{f"robustness, {c}": ("docs/results/robustness.md", lambda c=c, label=label: _robustness_row(c, label))
       for c, label in ROBUSTNESS_LABELS.items()},
    **{f"Theorem 1 A, {c}": ("docs/results/robustness.md", lambda c=c: _theorem1a_row(c, ROBUSTNESS_LABELS[c]))
       for c in ("arc", "drc")},
    "robustness study's wall time": ("docs/results/robustness.md", lambda: (
        f"{_json('results/robustness/robustness.json')['wall_s'] / 60:.1f} min in all")),
    "engine, matched batch": ("docs/engine.md", lambda: _engine_row("matched", "matched, default gains")),
    "engine, tuning batch": ("docs/engine.md", lambda: _engine_row("tuning", "tuning, campaign's tuned ARC gains")),
    "engine, tuning step": ("docs/engine.md", _tuning_step),
    "tuned ARC / DRC": ("README.md", lambda: _paired("drc", "{0:.2f}× DRC's [{1:.2f}, {2:.2f}]")),
    "tuned ARC / AC": ("README.md", lambda: _paired("ac", "{0:.2f}× AC's [{1:.2f}, {2:.2f}]")),
    "tuned ARC / PID": ("README.md", lambda: _paired("pid", "{0:.4f}× PID's [{1:.4f}, {2:.4f}]")),
    "main job's wall time": ("docs/results/compare.md",
                             lambda: f"({_json('results/compare/compare.json')['wall_s']:.1f} s for all five"),
}


@pytest.mark.parametrize("name", list(CLAIMS))
def test_quoted_numbers_are_the_committed_jsons(name):
    page, claim = CLAIMS[name]
    text = " ".join((ROOT / page).read_text().split())  # a claim may wrap across lines
    assert claim() in text, f"{page} should quote {claim()!r} ({name})"
