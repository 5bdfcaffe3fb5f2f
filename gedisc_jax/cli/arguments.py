"""Reading the command line: ``key=value`` overrides parsed and checked (the closest valid name suggested), a
run's config composed and validated, a run to resume loaded. A bad input raises ``faults.BadInput`` (one line,
exit code 2 once ``cli.process`` reports it); nothing heavy is imported and nothing is written."""
from __future__ import annotations

from gedisc_jax import config
from gedisc_jax.config import RUN_KEYS, ConfigError, check_positive_int, split_config, validate, validate_run_options
from gedisc_jax.faults import BadInput
from gedisc_jax.reporting.results import CONFIG_FILE, SUMMARY_FILE


HELP_HINT = "python -m experiments.run --help lists"  # the command that lists envs, algorithms, presets and keys


def closest(value, choices) -> str | None:
    """The valid choice nearest to ``value`` (difflib, case-insensitive), or None if none is near."""
    import difflib

    if not isinstance(value, str):
        return None
    by_lower = {str(c).lower(): str(c) for c in choices}
    match = difflib.get_close_matches(value.lower(), list(by_lower), n=1, cutoff=0.6)
    return by_lower[match[0]] if match else None


def unknown_value(what: str, shown: str, value, choices, listed: str) -> str:
    """The one line for a value that is not among ``choices``: ``shown`` (e.g. ``env='humanoidd'``), the
    closest choice, and either every choice (a few) or the command that lists them (``listed``: its noun)."""
    near = closest(value, choices)
    line = f"{shown} is not a known {what}"
    if near is not None:
        line += f"; did you mean {near}?"
    if len(choices) <= 12:
        return line + f" (choose one of: {', '.join(map(str, choices))})"
    return line + f" ({HELP_HINT} the {listed})"


def known_keys() -> list[str]:
    """Every key a ``key=value`` override may set (``config.known_keys``)."""
    return config.known_keys()


def parse_argument(arg: str):
    """One ``key=value`` argument parsed as Hydra does, or a one-line error (exit 2) that says what is wrong:
    an option written ``--key=value``, an unclosed list or quote, something that is not key=value."""
    from hydra.core.override_parser.overrides_parser import OverridesParser

    if arg.startswith("-"):
        bare = arg.lstrip("-")
        fix = f"write {bare}" if "=" in bare else f"write {bare}=VALUE"
        raise BadInput(f"{arg!r}: arguments are key=value without dashes; {fix}")
    try:
        (o,) = OverridesParser.create().parse_overrides([arg])
        return o
    except Exception:  # Hydra's grammar errors are multi-line parser traces
        pass
    for opening, closing in ("[]", "{}", "()"):
        if arg.count(opening) != arg.count(closing):
            raise BadInput(f"{arg!r} has {arg.count(opening)} '{opening}' but {arg.count(closing)} '{closing}'; "
                 f"a list is written key=[a,b]")
    for quote in "'\"":
        if arg.count(quote) % 2:
            raise BadInput(f"{arg!r} has an unclosed {quote}; quote a value as key='a b' (inside your shell's quotes)")
    if "=" not in arg:
        raise BadInput(f"{arg!r} is not key=value ({HELP_HINT} the keys)")
    raise BadInput(f"cannot read {arg!r} as key=value (a list is key=[a,b], a string with spaces key='a b')")


def check_overrides(overrides: list[str], own: tuple = ()) -> list:
    """Every argument parsed (``parse_argument``), its key known (or in ``own``: a command's own keys) and an
    env, algo or preset value one that exists; else one line naming the value and the closest valid one."""
    from gedisc_jax.envs.registry import ENV_LISTS, ENV_NAMES

    keys = known_keys()
    parsed = []
    for arg in overrides:
        o = parse_argument(arg)
        key, value = o.key_or_group, o.value()
        if key not in keys and key not in own:
            raise BadInput(unknown_value("config key", repr(key), key, keys + list(own), "keys"))
        names = {"env": (ENV_NAMES, "env", "envs"), "algo": (config.ALGOS, "algorithm", "algorithms"),
                 "preset": (config.PRESETS, "preset", "presets")}
        if key in names and isinstance(value, str) and not o.is_sweep_override():
            choices, what, listed = names[key]
            if value not in choices and not (key == "env" and value in ENV_LISTS and "env" in own):
                raise BadInput(unknown_value(what, f"{key}={value!r}", value, choices, listed))
        parsed.append(o)
    return parsed


def compose(overrides: list[str]) -> dict:
    """``config.compose`` with its ConfigError as a one-line error (exit 2); names and keys checked first
    (``check_overrides``: the closest valid one suggested)."""
    check_overrides(overrides)
    try:
        return config.compose(overrides)
    except ConfigError as e:
        raise BadInput(str(e)) from None


def choices_text() -> str:
    """What ``run --help`` lists: the envs, algorithms, presets and every config key."""
    import textwrap

    from gedisc_jax.envs.registry import ATARI_ENVS, ENV_NAMES

    def wrap(head, items, indent="  "):
        return f"{indent}{head}:\n" + textwrap.fill(", ".join(items), 100, initial_indent=indent + "  ",
                                                     subsequent_indent=indent + "  ")

    games = [e.split("/", 1)[1] for e in ATARI_ENVS]
    return "\n".join([
        "envs (env=NAME):",
        wrap("JAX physics (Brax/MJX) and gymnax", [e for e in ENV_NAMES if "/" not in e]),
        wrap("gymnasium, stepped on the host", [e for e in ENV_NAMES if e.startswith("gym/")]),
        wrap(f"Atari: atari/<Game>, {len(games)} games (envs=atari49 in experiments.compare)", games),
        wrap("algorithms (algo=NAME)", config.ALGOS, ""),
        wrap("presets (preset=NAME)", config.PRESETS, ""),
        wrap("keys (key=value; defaults and comments in gedisc_jax/core/config.py, conf/algo/<algo>.yaml)",
             known_keys(), ""),
    ])


def positive_int(name: str, value) -> None:
    """``config.check_positive_int`` as a one-line error (exit 2)."""
    try:
        check_positive_int(name, value)
    except ConfigError as e:
        raise BadInput(str(e)) from None


def check_run_keys(flat: dict) -> None:
    positive_int("seeds", flat["seeds"])
    positive_int("chunks", flat["chunks"])
    if flat["compile_cache"] is not None and not isinstance(flat["compile_cache"], str):
        raise BadInput(f"compile_cache={flat['compile_cache']!r} must be a directory or null (no persistent compilation cache)")
    if isinstance(flat["seed"], bool) or not isinstance(flat["seed"], int) or flat["seed"] < 0:
        raise BadInput(f"seed={flat['seed']!r} must be a non-negative integer")
    for k in ("progress", "distributed"):
        if not isinstance(flat[k], bool):
            raise BadInput(f"{k}={flat[k]!r} must be true or false")
    v = flat["checkpoint_every"]
    if isinstance(v, bool) or not isinstance(v, int) or v < 0:
        raise BadInput(f"checkpoint_every={v!r} must be a non-negative integer (iterations; 0 = no checkpoints)")
    positive_int("keep_checkpoints", flat["keep_checkpoints"])
    try:
        validate_run_options(flat)
    except ConfigError as e:
        raise BadInput(str(e)) from None


def resume_dir_arg(argv: list[str], what: str, keeps: str) -> tuple:
    """``resume=DIR`` (alone, or with progress=) of a run, comparison or sweep: (DIR or None, the
    progress= arguments). Any other argument is a one-line error, exit 2: a resumed ``what`` keeps its
    own arguments (``keeps``, a file inside DIR)."""
    from pathlib import Path

    directory, progress = None, []
    for a in argv:
        key, _, value = a.partition("=")
        if key == "resume":
            directory = Path(value)
        elif key == "progress":
            progress = [a]
        else:
            raise BadInput(f"{a!r} cannot be combined with resume=: a resumed {what} keeps its own arguments "
                 f"({directory or what.upper() + '_DIR'}/{keeps})")
    return directory, progress


def load_for_resume(argv: list[str]) -> tuple:
    """``resume=RUN_DIR`` (alone, or with progress=): the run's own saved config, validated."""
    from pathlib import Path

    from omegaconf import OmegaConf

    run_dir = None
    for a in argv:
        key, _, value = a.partition("=")
        if key == "resume":
            run_dir = Path(value)
        elif key != "progress":
            raise BadInput(f"{a!r} cannot be combined with resume=: a resumed run keeps its own config ({run_dir or 'RUN_DIR'}"
                 f"/{CONFIG_FILE})")
    if run_dir is None or not (run_dir / CONFIG_FILE).is_file():
        raise BadInput(f"resume={str(run_dir)!r} is not a run directory (no {CONFIG_FILE})")
    if (run_dir / SUMMARY_FILE).exists():
        raise BadInput(f"resume={str(run_dir)!r}: this run already finished ({SUMMARY_FILE} exists); nothing to resume")
    if not (run_dir / "checkpoints").is_dir():
        raise BadInput(f"resume={str(run_dir)!r} has no checkpoints/ (was it started with checkpoint_every > 0?)")
    flat = OmegaConf.to_container(OmegaConf.load(run_dir / CONFIG_FILE), resolve=True)
    defaults = OmegaConf.to_container(OmegaConf.load(config.CONF_DIR / "config.yaml"))
    for k in RUN_KEYS:  # a run key added after that run was started: its default
        flat.setdefault(k, defaults[k])
    for a in argv:
        if a.startswith("progress="):
            flat["progress"] = a.partition("=")[2].lower() == "true"
    return (*split_run(flat), run_dir)


def split_run(flat: dict) -> tuple:
    """(cfg, hp, run_opts, train config) of a flat config, validated; a one-line error otherwise."""
    run_opts = {k: flat.pop(k) for k in RUN_KEYS}
    try:
        cfg, hp = split_config(flat)
        validate(cfg, hp)
    except ConfigError as e:
        raise BadInput(str(e)) from None
    return cfg, hp, run_opts, flat


def resolve(overrides: list[str]) -> tuple:
    """Compose and validate one run's config: (cfg, hp, run_opts, flat_config), or a one-line error
    and exit code 2. Nothing heavy is imported and nothing is written."""
    flat = compose(overrides)
    check_run_keys(flat)
    return split_run(flat)
