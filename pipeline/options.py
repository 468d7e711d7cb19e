"""The options several commands share, declared once.

The variant, the base checkpoint, the shard and cache roots and the device are declared
here; the Dask options are in ``pipeline.cluster``. Every default path derives from one data
root: ``tempens --data DIR <command>`` (or ``TEMPENS_DATA``; default ``data``), which the
Makefile's ``DATA`` sets too.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
from pathlib import Path
from typing import Any

from model.variant import DATASETS, VARIANTS

#: The environment variable that carries the data root (to DDP ranks and study stages too).
DATA_ENV = "TEMPENS_DATA"
#: The read-only folder beside the repository, and its four real AV2 scenarios (val/).
SHARED = Path(__file__).resolve().parents[2] / "shared"
AV2_FIXTURES = SHARED / "av2-fixtures"


def data_root() -> Path:
    """The root every default path lies under."""
    return Path(os.environ.get(DATA_ENV) or "data")


def data_path(*parts: str) -> Path:
    """A default path under the data root, e.g. ``data_path("shards")``."""
    return data_root().joinpath(*parts)


def variant_names(lagged: bool = False) -> list[str]:
    """The ``--variant`` choices: the variants of ``model.variant``, and with ``lagged`` their
    frames one step back (``<name>-lag1``, the consistency diagnostic's cache) where the
    oldest frame has a step before it to spare."""
    names = list(VARIANTS)
    if not lagged:
        return names
    return names + [v.lagged(1).name for v in VARIANTS.values()
                    if v.frame_steps[0] >= v.num_historical_steps]


def add_variant(parser: argparse.ArgumentParser, default: str | None = "50_60",
                choices: list[str] | None = None, lagged: bool = False,
                help: str | None = None) -> None:
    """``--variant`` (a name; ``model.variant.get_variant`` turns it into the Variant)."""
    parser.add_argument("--variant", default=default, choices=choices or variant_names(lagged),
                        help=help or f"streaming variant (default {default})")


def add_format(parser: argparse.ArgumentParser, help: str) -> None:
    """``--format``: the dataset whose files a command reads or writes (av2 or av1)."""
    parser.add_argument("--format", choices=list(DATASETS), default="av2",
                        help=f"{help} (default: av2)")


def synth_root(format: str) -> Path:
    """Where ``tempens synth`` writes a world of ``format`` by default."""
    return data_path(f"{format}-synth")


def add_base_ckpt(parser: argparse.ArgumentParser, required: bool = True,
                  help: str = "the frozen base checkpoint (base.ckpt)") -> None:
    parser.add_argument("--base-ckpt", type=Path, required=required, default=None, help=help)


def add_shards(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--shards", type=Path, default=data_path("shards"),
                        help="shard root, holding <split>/manifest.json (default "
                             "<data>/shards)")


def add_cache(parser: argparse.ArgumentParser, default: Path | None = None,
              help: str = "query cache root: <cache>/<variant>/<split>.zarr "
                          "(default <data>/cache)") -> None:
    parser.add_argument("--cache", type=Path, default=default or data_path("cache"), help=help)


def resolve_device(name: str) -> str:
    """``auto``: cuda when torch sees a GPU, else cpu; any other name as it is."""
    if name != "auto":
        return name
    import torch  # only when asked: most commands' parsers never need it

    return "cuda" if torch.cuda.is_available() else "cpu"


def add_device(parser: argparse.ArgumentParser, default: str = "cpu",
               help: str = "where the models run", per_worker: bool = False) -> None:
    """``--device``; ``auto`` is resolved here, or by each Dask worker with ``per_worker``
    (a worker may see a GPU the driver does not)."""
    parser.add_argument("--device", default=default,
                        type=str if per_worker else resolve_device,
                        help=f"{help}: cpu, cuda[:i] or auto (cuda when present; default "
                             f"{default})")


def spec_fields(spec: Any) -> dict[str, Any]:
    """A stage spec's values by option dest: nested specs (a ``ClusterSpec``) flattened, a
    field renamed by its ``dest`` metadata (``TrainBaseSpec.overrides`` is ``--set``)."""
    out: dict[str, Any] = {}
    for f in dataclasses.fields(spec):
        value = getattr(spec, f.name)
        if dataclasses.is_dataclass(value):
            out.update(spec_fields(value))
        else:
            out[f.metadata.get("dest", f.name)] = value
    return out


def spec_argv(parser: argparse.ArgumentParser, spec: Any) -> list[str]:
    """The command line that ``parser`` (a command's) parses back into ``spec``, every
    value spelled out (so a changed default cannot change a recorded stage), under the
    option declared for it: the command's own parser is the one place its flags are spelled.
    None (an option's "not given") and False (a flag not set) are left out."""
    actions = {a.dest: a for a in parser._actions if a.option_strings}
    argv: list[str] = []
    for dest, value in spec_fields(spec).items():
        if dest not in actions:
            raise KeyError(f"{type(spec).__name__}.{dest} is no option of {parser.prog}")
        action = actions[dest]
        if isinstance(action, argparse.BooleanOptionalAction):  # --x / --no-x: say which
            argv.append(action.option_strings[0 if value else 1])
            continue
        if value is None or value is False:
            continue
        flag = max(action.option_strings, key=len)
        if isinstance(action, argparse._StoreTrueAction):
            argv.append(flag)
        elif isinstance(action, argparse._AppendAction):
            for item in value:
                argv += [flag, str(item)]
        elif action.nargs in ("+", "*") or isinstance(action.nargs, int):
            argv += [flag, *map(str, value)] if value or action.nargs == "*" else []
        else:
            argv += [flag, str(value)]
    return argv


def spec_from_args(cls: type, args: argparse.Namespace) -> Any:
    """``cls`` (a stage spec) from a command's parsed options, by the same names
    ``spec_argv`` uses; lists become tuples, so that specs compare and hash."""
    values = {}
    for f in dataclasses.fields(cls):
        if isinstance(f.default, type) or (dataclasses.is_dataclass(f.default)):
            values[f.name] = spec_from_args(type(f.default), args)
            continue
        value = getattr(args, f.metadata.get("dest", f.name))
        values[f.name] = tuple(value) if isinstance(value, list) else value
    return cls(**values)
