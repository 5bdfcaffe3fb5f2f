"""docs/USAGE.md's key table writes out defaults for the reader; they must be the defaults the code composes
(the dataclasses of core/config.py, conf/config.yaml's run keys), so a changed default fails here until the
table says it too."""
import re
from pathlib import Path

import yaml

USAGE = Path(__file__).resolve().parents[1] / "docs" / "USAGE.md"
NOT_A_VALUE = ("env's own", "none")  # defaults the table describes in words (checked by their own tests)


def _table_defaults():
    """{key: written default} from the rows `| `k1`, `k2` | d1, d2 | meaning |` of the key table."""
    text = USAGE.read_text()
    table = text[text.index("| key | default | meaning |"):]
    table = table[:table.index("\n\n")]
    out = {}
    for line in table.splitlines()[2:]:
        cells = [c.strip() for c in line.strip("|").split("|")]
        keys = re.findall(r"`([a-z_0-9]+)`", cells[0])
        written = re.sub(r"\s*\(.*\)$", "", cells[1])  # "64 (PPO: 1)", "null (= `total_steps`)"
        if written in NOT_A_VALUE:
            continue
        values = [v.strip().strip("`") for v in written.split(",")]
        assert len(values) == len(keys), (line, keys, values)
        out.update(zip(keys, values))
    return out


def _parse(written):
    value = yaml.safe_load(written)
    if isinstance(value, str):
        try:
            return float(value)  # "1e6"
        except ValueError:
            return value
    return value


def test_usage_table_defaults_are_the_composed_defaults():
    from gedisc_jax.config import compose

    composed = compose([])
    table = _table_defaults()
    assert len(table) >= 30, sorted(table)  # the table is read, not silently skipped
    wrong = {k: (w, composed[k]) for k, w in table.items() if _parse(w) != composed[k]}
    assert not wrong, f"docs/USAGE.md's defaults differ from the code's (written, composed): {wrong}"
