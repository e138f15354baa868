"""Options built from the configuration dataclasses, and the flags every scan reader takes.

An option that sets a configuration value is made from the dataclass field itself
(:func:`add_config_option`): its type is the field's, its help the field's documentation, and
its value lands on that field, so an option and its configuration key cannot drift apart.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import re
from pathlib import Path
from typing import Any, get_type_hints

from pointcrack3d.config import (
    Config,
    _build,
    _coerce,
    apply_overrides,
    config_to_dict,
    load_config,
)
from pointcrack3d.errors import ConfigError

#: Prefix of the ``dest`` of an option that sets a configuration value.
_DEST = "config:"
#: Help of every ``--model`` option.
MODEL_HELP = (
    "model file, or a shipped model: default (the default) or rock (trained on simulated "
    "rock alone)"
)


def field_docs(cls: type) -> dict[str, str]:
    """The ``Attributes:`` entries of a dataclass's docstring, by field name, on one line."""
    docs: dict[str, str] = {}
    text = inspect.getdoc(cls) or ""
    _, _, section = text.partition("Attributes:\n")
    name = None
    for line in section.splitlines():
        match = re.match(r"^    (\w+): (.*)$", line)
        if match:
            name = match.group(1)
            docs[name] = match.group(2).strip()
        elif name and line.startswith("        "):
            docs[name] += " " + line.strip()
        elif line.strip():
            break
    return docs


def config_field(key: str) -> tuple[type, str, Any]:
    """(the stage's dataclass, the field name, its type hint) of ``stage.field``."""
    stage, _, name = key.partition(".")
    stages = get_type_hints(Config)
    if stage not in stages or name not in get_type_hints(stages[stage]):
        raise ConfigError(f"no configuration key {key!r}")
    cls = stages[stage]
    return cls, name, get_type_hints(cls)[name]


def add_config_option(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    key: str,
    flag: str | None = None,
    *,
    help: str | None = None,
    metavar: str | None = None,
    choices: tuple[str, ...] | None = None,
) -> None:
    """Add ``--FLAG`` (default: the field name with dashes) setting configuration ``key``
    (``stage.field``); its help is the field's documentation unless ``help`` is given, and
    its value one of ``choices`` where given."""
    cls, name, hint = config_field(key)
    flag = flag or "--" + name.replace("_", "-")
    text = help or field_docs(cls).get(name, "")

    def parse(value: str) -> Any:
        if choices is not None and value not in choices:
            raise argparse.ArgumentTypeError(f"{value!r}: expected one of {', '.join(choices)}")
        try:
            return _coerce(value, hint, flag)
        except ConfigError as exc:
            raise argparse.ArgumentTypeError(str(exc).partition(": ")[2]) from None

    parser.add_argument(
        flag,
        dest=_DEST + key,
        type=parse,
        default=None,
        metavar=metavar or ("|".join(choices) if choices else name.upper()),
        help=f"{text} [{key}]".replace("%", "%%"),
    )


def config_options(args: argparse.Namespace) -> dict[str, Any]:
    """``stage.field -> value`` of the configuration options given on the command line."""
    return {
        dest[len(_DEST) :]: value
        for dest, value in vars(args).items()
        if dest.startswith(_DEST) and value is not None
    }


def add_config_arguments(p: argparse.ArgumentParser) -> None:
    """``--config FILE`` and ``--set stage.key=value``."""
    p.add_argument("--config", metavar="FILE", help="YAML configuration (see configs/default.yaml)")
    p.add_argument(
        "--set",
        metavar="STAGE.KEY=VALUE",
        action="append",
        default=[],
        help="override one configuration value, e.g. --set detect.radius=0.05 (repeatable)",
    )


def resolve_config(args: argparse.Namespace) -> Config:
    """The configuration file, then ``--set``, then the command's own options."""
    return apply_options(apply_overrides(load_config(args.config), args.set), args)


def apply_options(config: Config, args: argparse.Namespace) -> Config:
    """``config`` with the values of the command's configuration options."""
    by_stage: dict[str, dict[str, Any]] = {}
    for key, value in config_options(args).items():
        stage, _, name = key.partition(".")
        by_stage.setdefault(stage, {})[name] = value
    for stage, values in by_stage.items():
        section = getattr(config, stage)
        merged = {**config_to_dict(section), **values}
        config = dataclasses.replace(config, **{stage: _build(type(section), merged, stage)})
    return config


def add_input_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the field-mapping flags that every command reading a scan accepts."""
    g = parser.add_argument_group("input field mapping")
    g.add_argument("--intensity-field", metavar="NAME",
                   help="file field to use as intensity (default: intensity, "
                   "scalar_Scalar_field, reflectance, ...; 'none' for none)")  # fmt: skip
    g.add_argument("--label-field", metavar="NAME",
                   help="file field to use as labels (default: label, class, "
                   "classification, scalar_Classification, ...; 'none' for none)")  # fmt: skip
    g.add_argument(
        "--instance-field",
        metavar="NAME",
        help="file field to use as crack instance ids (default: instance, ...)",
    )
    g.add_argument("--labels-file", metavar="NPY",
                   help=".npy bool/int array with one label per point, in file order")  # fmt: skip
    g.add_argument(
        "--columns",
        metavar="A,B,...",
        help="column names of an XYZ/TXT/CSV file, e.g. x,y,z,r,g,b,intensity",
    )


def input_mapping(args: argparse.Namespace) -> dict:
    """The field choices of :func:`add_input_arguments` flags, as ``read_cloud`` takes them."""
    columns = getattr(args, "columns", None)
    return dict(
        intensity_field=getattr(args, "intensity_field", None),
        label_field=getattr(args, "label_field", None),
        instance_field=getattr(args, "instance_field", None),
        labels_file=getattr(args, "labels_file", None),
        columns=None if columns is None else [c.strip() for c in columns.split(",")],
    )


def read_input(path: str, args: argparse.Namespace, nonfinite: str = "drop"):
    """Read ``path`` with the field mapping given by :func:`add_input_arguments` flags."""
    from pointcrack3d.io import read_cloud

    return read_cloud(path, nonfinite=nonfinite, **input_mapping(args))


def check_outputs(paths, overwrite: bool) -> None:
    """Refuse, before any work, to replace an existing output without ``overwrite``, or to
    write into a folder that cannot be written (a file in the way, no permission, a system
    folder such as /proc; :func:`writable_folder`)."""
    from pointcrack3d.errors import OutputExistsError

    paths = [Path(p) for p in paths]
    if not overwrite:
        for path in paths:
            if path.exists():
                raise OutputExistsError(path)
    for folder in dict.fromkeys(p.parent for p in paths):
        writable_folder(folder)


def writable_folder(folder: Path) -> Path:
    """``folder``, checked writable without making it: its nearest existing ancestor must be a
    folder that a file can be made in (and removed again); else BadInputError naming it."""
    import os
    import tempfile

    from pointcrack3d.errors import BadInputError

    folder = Path(folder) if str(folder) else Path(".")
    existing = folder
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        raise BadInputError(existing, "is a file, not a folder: cannot write outputs into it")
    try:
        fd, probe = tempfile.mkstemp(prefix=".pointcrack3d-probe.", dir=existing)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        raise BadInputError(folder, f"cannot write outputs here: {exc.strerror or exc}") from None
    return folder
