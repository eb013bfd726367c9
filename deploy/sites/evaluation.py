"""``lcdm sites eval DIR``: the evaluation table of a bundle, from the results its parties
pooled.

After the evaluation each agent holds its own results (``eval/agent_eval/<party>.json``: its
profit and emission per test day) and the DSO its hours (``eval/dso_results.jsonl``), each on
its own machine. Those who agree to pool them copy those files back into their folders of the
operator's bundle; this writes ``DIR/eval.json``, the summary ``lcdm up`` writes for a run on
one machine (``deploy.run.metrics.summarize_eval``), naming every file still missing.
"""

from __future__ import annotations

import json
from pathlib import Path

from bus_schema.files import atomic_write_text
from deploy.bus import acl
from deploy.run.metrics import summarize_eval
from deploy.sites.plan import EVAL, PLAN_FILE, SitePlan

EVAL_FILE = "eval.json"


def bundle_eval(bundle: Path) -> dict:
    """The summary of the bundle's evaluation, written to ``bundle/eval.json``; ValueError
    naming every result file that is not in its party's folder."""
    bundle = Path(bundle)
    plan = SitePlan.model_validate_json((bundle / PLAN_FILE).read_text())
    agents = [bundle / p.name / EVAL.eval_file(p.name) for p in plan.parties if p.role == "agent"]
    results = bundle / acl.DSO / EVAL.dso_results
    if missing := [str(f) for f in [*agents, results] if not f.is_file()]:
        raise ValueError(
            f"{', '.join(missing)}: missing (copy each party's eval/ results back into its "
            "folder of the bundle after the evaluation)"
        )
    summary = summarize_eval(agents, results)
    summary["algo"], summary["scenario"] = plan.algo, plan.scenario
    atomic_write_text(bundle / EVAL_FILE, json.dumps(summary, indent=1))
    return summary
