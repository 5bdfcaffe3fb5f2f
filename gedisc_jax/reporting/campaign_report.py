"""A campaign's table: campaign.md, a row per program of the plan (module, args, status, wall time: of its
recorded attempts when finished, else of its last, attempts, estimate), from the state ``host.campaign``
keeps in campaign.json."""
from __future__ import annotations


def campaign_markdown(programs: list, state: dict) -> str:
    """``programs``: the plan's (``host.campaign.Program``: name, module, args, estimate_s)."""
    recs = state["programs"]
    n_done = sum(recs[p.name].get("status") == "finished" for p in programs)
    lines = [f"# Campaign: {n_done} of {len(programs)} programs finished", "",
             "| program | module | args | status | wall s | attempts | estimate s |", "|---|---|---|---|---|---|---|"]
    for p in programs:
        r = recs[p.name]
        wall = r.get("wall_s") if r.get("status") == "finished" else (r["attempts"][-1]["wall_s"] if r.get("attempts") else None)
        lines.append(f"| {p.name} | {p.module} | `{' '.join(p.args)}` | {r.get('status', 'pending')} | "
                     f"{'' if wall is None else wall} | {len(r.get('attempts', []))} | {p.estimate_s:.0f} |")
    return "\n".join(lines) + "\n"
