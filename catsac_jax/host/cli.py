"""The command line's `key=value` arguments as a typed Config (and `--help`): one line of error
for an unknown key (with a did-you-mean), a wrong type, a repeated key or a bad sweep; and
`answer_at_once`, which gives the help and these refusals before the trainer's imports."""

from __future__ import annotations

import dataclasses
import difflib
import os
import sys

from omegaconf import OmegaConf
from omegaconf.errors import OmegaConfBaseException

from catsac_jax.config import (
    OPERATIONAL,
    SWEEPABLE,
    Config,
    ConfigError,
    check_loop_sizes,
    field_help,
    resolve,
)
from catsac_jax.host import launch

HELP_FLAGS = ("-h", "--help", "help")


def wants_help(argv: list[str]) -> bool:
    return any(a in HELP_FLAGS for a in argv)


def answer_at_once(argv: list[str]) -> None:
    """The command line's `--help`, and the refusals the arguments alone decide (the parser;
    for a new run also the ranges and combinations of `config.resolve` and the loop sizes:
    the first checks a run makes, in the same order, with the same one-line errors), before
    `train` imports JAX, Brax and MuJoCo (~7 CPU-s). Exits 0 after the help, 2 on a bad
    argument; returns if the run may go on. A resume's config is its run directory's, so
    only its arguments' syntax is checked here. The launch variables of a multi-process run
    come first, as in `train.main`; every process refuses a bad argument before it joins the
    others."""
    if wants_help(argv):
        try:
            print(usage(), flush=True)
        except BrokenPipeError:  # `--help | head`: the reader has what it wanted
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no error at exit
        sys.exit(0)
    try:
        launch.coordinator()  # JAX's launch variables, all or none
        cfg, _ = parse_args(argv)
        if not cfg.resume:
            check_loop_sizes(resolve(cfg))
    except (ConfigError, launch.LaunchError) as err:
        print(f"error: {err}", file=sys.stderr)
        sys.exit(2)


def usage() -> str:
    lines = ["usage: python -m catsac_jax.train [key=value ...]", "",
             "Trains CAT-SAC or SAC on a Brax environment. Keys (default: doc):"]
    for name, (default, doc) in field_help().items():
        if name == "sweep":
            lines.append("  sweep.<key>=v1,v2,...".ljust(34) + f" {doc}")
            continue
        lines.append(f"  {name}={_shown(default)}".ljust(34) + f" {doc}")
    return "\n".join(lines)


def _shown(default) -> str:
    return "" if default is None else str(default).lower() if isinstance(default, bool) else str(default)


def reference() -> str:
    """docs/config.md: every key with its default and doc, from the Config itself (a test
    checks that the file is this text, so it cannot drift from the code)."""
    resumable = set(OPERATIONAL) - {"run_dir", "resume"}  # lifecycle.RESUME_OVERRIDABLE
    lines = ["# Every configuration key", "",
             "Generated from `catsac_jax/config.py` by `make docs`; do not edit by hand.",
             "Give each as `key=value` to `python -m catsac_jax.train` (or as a field of "
             "`catsac_jax.config.Config` from Python). Integer keys also take `1e6` or "
             "`200_000`; a string key's value is taken as typed (a path with spaces, `#` or "
             "`: ` included; `${` is refused). The defaults are the paper's Table 2 unless "
             "noted.", "",
             "Sweepable: a grid over the key (`sweep.<key>=v1,v2,...`) trains as one program. "
             "On resume: the key may be given with `resume=` (every other key is the run's own).",
             "", "| key | default | doc | sweepable | on resume |", "|---|---|---|---|---|"]
    for name, (default, doc) in field_help().items():
        if name == "sweep":
            lines.append(f"| `sweep.<key>` | | {doc} | | |")
            continue
        lines.append(f"| `{name}` | `{_shown(default)}` | {doc.replace('|', '/')} | "
                     f"{'yes' if name in SWEEPABLE else ''} | "
                     f"{'yes' if name in resumable else ''} |")
    return "\n".join(lines) + "\n"


def parse_args(argv: list[str]) -> tuple[Config, set[str]]:
    """`key=value` arguments -> (config, keys given). Raises ConfigError with one line. A
    string key's value is taken as typed (a path with ` #`, `: `, `${` or a name like `true`
    stays itself; YAML would cut, reject or convert it); an empty one is None where the key
    may be."""
    names = [f.name for f in dataclasses.fields(Config)]
    int_fields = {f.name for f in dataclasses.fields(Config) if f.type in ("int", int, "int | None")}
    str_fields = {f.name: f.type == "str | None" for f in dataclasses.fields(Config)
                  if f.type in ("str", str, "str | None")}
    merged = OmegaConf.structured(Config)
    given, literal = set(), {}
    sweep: dict[str, list[float]] = {}
    for arg in argv:
        key, sep, value = arg.partition("=")
        if not sep or not key:
            raise ConfigError(f"expected key=value, got {arg!r} (see --help)")
        if key.startswith("sweep."):
            _parse_sweep(key.removeprefix("sweep."), value, names, sweep)
            given.add("sweep")
            continue
        if key not in names:
            close = difflib.get_close_matches(key, names, n=1)
            hint = f" (did you mean {close[0]}?)" if close else " (see --help)"
            raise ConfigError(f"unknown key {key!r}{hint}")
        if key in given:
            raise ConfigError(f"key {key!r} given twice")
        if key in int_fields:  # accept 1e6 and 200_000 for integer keys
            try:
                as_float = float(value)
                if as_float.is_integer():
                    value = str(int(as_float))
            except ValueError:
                pass
        given.add(key)
        if key in str_fields:
            if not value and not str_fields[key]:
                raise ConfigError(f"{key}= needs a value (see --help)")
            literal[key] = value or None
            continue
        try:
            merged = OmegaConf.merge(merged, OmegaConf.from_dotlist([f"{key}={value}"]))
        except OmegaConfBaseException:
            kind = {"int": "an integer", "float": "a number", "bool": "true or false",
                    "str": "a string"}
            ftype = next(f.type for f in dataclasses.fields(Config) if f.name == key)
            wanted = kind.get(str(ftype).replace(" | None", ""), "a valid value")
            raise ConfigError(f"{key}={value} is not {wanted}") from None
    both = sorted(set(sweep) & given)
    if both:
        raise ConfigError(f"{both[0]} is both set and swept: give {both[0]}=... or sweep.{both[0]}=...")
    cfg = dataclasses.replace(OmegaConf.to_object(merged), **literal)
    return (dataclasses.replace(cfg, sweep=sweep) if sweep else cfg), given


def _parse_sweep(key: str, values: str, names: list[str], sweep: dict) -> None:
    """One `sweep.<key>=v1,v2,...` argument into `sweep`; the grid itself is checked by
    `config.resolve` (sweepable key, ranges, that the run uses the key)."""
    if key not in names:
        close = difflib.get_close_matches(key, SWEEPABLE, n=1)
        hint = f" (did you mean sweep.{close[0]}?)" if close else f" (sweepable: {', '.join(SWEEPABLE)})"
        raise ConfigError(f"unknown key 'sweep.{key}'{hint}")
    if key in sweep:
        raise ConfigError(f"key 'sweep.{key}' given twice")
    try:
        sweep[key] = [float(v) for v in values.split(",")]
    except ValueError:
        raise ConfigError(f"sweep.{key}={values} is not a comma-separated list of numbers") from None


if __name__ == "__main__":  # `make docs`: python -m catsac_jax.host.cli docs/config.md
    with open(sys.argv[1], "w") as fh:
        fh.write(reference())
