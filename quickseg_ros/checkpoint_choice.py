"""Which child checkpoint a cell serves: the trainer's newest, or one pinned (a model that passed
the cell's acceptance test, a roll back after a teaching turn that went wrong), and copies kept
for later. Plain file operations on a checkpoint folder; no ROS.

The trainer writes ``child_NNNNNN.pt`` and keeps the newest few: within minutes a good model
is pruned. So a pin is a copy, ``pinned_<name>``, and a kept model a copy under a name of the
user's (``before_xmas.pt``): neither matches the trainer's pattern, so it never prunes or
resumes from them. Copies are written whole or not at all (temporary file, fsync, rename).
A user's choice never becomes a path unchecked: it is a version number or a plain file name in
the folder.
"""
from __future__ import annotations

import math
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional

from .child import CHECKPOINT_NAME, CHILD_FORMAT, checkpoint_files, checkpoint_name
from .item_store import write_file_atomically
from .tutor import CheckpointError, load_checkpoint

PINNED_PREFIX = "pinned_"
# a kept copy's name: a plain file name (no folder, no leading dot), .pt
FILE_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,99}\.pt")
VERSION = re.compile(r"v?(\d{1,9})")


class ChoiceError(ValueError):
    """A choice of checkpoint that names no usable file; the message says why and what there is."""


def chosen_file(directory: Path, choice: str) -> Path:
    """The file ``choice`` names in ``directory``: a version ("12", "v12": child_000012.pt) or
    a .pt file's name there (a kept copy, a pin). ChoiceError where it is neither or not there."""
    directory = Path(directory)
    choice = str(choice).strip()
    version = VERSION.fullmatch(choice)
    if version:
        name = checkpoint_name(int(version.group(1)))
    elif FILE_NAME.fullmatch(choice) and ".." not in choice:
        name = choice
    else:
        raise ChoiceError(f"'{choice[:120]}' is neither a version number nor the name of a .pt file in "
                          f"'{directory}' (letters, digits, '_', '-', '.'; no folders)")
    path = directory / name
    if not path.is_file():
        there = ", ".join(p.name for p in checkpoint_files_and_copies(directory)) or "none"
        raise ChoiceError(f"no checkpoint '{name}' in '{directory}' (there: {there})")
    return path


def checkpoint_files_and_copies(directory: Path) -> list[Path]:
    """The trainer's checkpoints (oldest first), then the other .pt files: kept copies and pins."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    trainers = checkpoint_files(directory)
    copies = sorted(p for p in directory.glob("*.pt") if p not in trainers and FILE_NAME.fullmatch(p.name))
    return trainers + copies


def pinned_file(directory: Path) -> Optional[Path]:
    """The folder's pin, or None. Should a kill between a pin's copy and the removal of the
    one before have left two, the newer file is the pin."""
    pins = [p for p in Path(directory).glob(f"{PINNED_PREFIX}*.pt") if FILE_NAME.fullmatch(p.name)]
    return max(pins, key=lambda p: (p.stat().st_mtime_ns, p.name)) if pins else None


def pinned_source(pin: Path) -> str:
    """The name of the file a pin was copied from."""
    return pin.name[len(PINNED_PREFIX):]


def pin(source: Path) -> Path:
    """Copy ``source`` as its folder's pin (pinned_<name>) and remove any other pin; returns the
    pin. A pin given again is kept as it is. OSError (a full disk) leaves the old pin in place."""
    source = Path(source)
    target = source if source.name.startswith(PINNED_PREFIX) else source.with_name(PINNED_PREFIX + source.name)
    if target != source:
        write_file_atomically(target, source.read_bytes())
    for other in Path(source.parent).glob(f"{PINNED_PREFIX}*.pt"):
        if other != target:
            other.unlink(missing_ok=True)
    return target


def unpin(directory: Path) -> list[Path]:
    """Remove the folder's pins; returns what was removed."""
    removed = list(Path(directory).glob(f"{PINNED_PREFIX}*.pt"))
    for path in removed:
        path.unlink(missing_ok=True)
    return removed


def keep(directory: Path, choice: str, name: str) -> Path:
    """Copy the checkpoint ``choice`` names as ``name`` (".pt" added if missing) in the same
    folder, out of the trainer's reach; returns the copy. The name must be a plain file name
    that is neither the trainer's (child_NNNNNN.pt) nor a pin's, nor taken."""
    source = chosen_file(directory, choice)
    name = str(name).strip()
    if not name.endswith(".pt"):
        name += ".pt"
    if not FILE_NAME.fullmatch(name) or ".." in name:
        raise ChoiceError(f"'{name[:120]}' is not a plain file name (letters, digits, '_', '-', '.'; no folders)")
    if CHECKPOINT_NAME.fullmatch(name) or name.startswith(PINNED_PREFIX):
        raise ChoiceError(f"'{name}' is a name the trainer or a pin uses (child_NNNNNN.pt, {PINNED_PREFIX}*): "
                          f"the copy would be pruned or replaced; choose another")
    target = Path(directory) / name
    if target.exists():
        raise ChoiceError(f"'{target}' exists: choose another name, or remove it first")
    write_file_atomically(target, source.read_bytes())
    return target


@dataclass
class CheckpointSummary:
    """What a child checkpoint holds, for a person choosing one."""

    name: str
    version: int = 0
    created: float = math.nan  # unix time its trainer wrote it
    images_seen: int = 0
    labels: dict[int, str] = field(default_factory=dict)
    validation_miou: float = math.nan  # on the trainer's synthetic validation scenes, before it was written
    size_bytes: int = 0
    error: str = ""  # why it does not load ("" where it does)


def summarise(path: Path) -> CheckpointSummary:
    """The checkpoint's version, items, images and validation; a file that does not load is
    summarised by the reason."""
    path = Path(path)
    summary = CheckpointSummary(path.name, size_bytes=path.stat().st_size)
    try:
        payload = load_checkpoint(path, CHILD_FORMAT)
        summary.version = int(payload["version"])
        summary.created = float(payload.get("created", math.nan))
        summary.images_seen = int(payload.get("images_seen", 0))
        summary.labels = {int(k): str(v) for k, v in payload["labels"].items()}
        summary.validation_miou = float(payload.get("validation", {}).get("miou", math.nan))
    except CheckpointError as error:
        summary.error = str(error)
    except (KeyError, TypeError, ValueError, AttributeError) as error:
        summary.error = f"checkpoint '{path}' is not a child checkpoint: {type(error).__name__}: {error}"
    return summary


def checkpoint_table(directory: Path, served: str = "") -> str:
    """Every checkpoint of the folder, a line each: the trainer's, then the kept copies and the
    pin; ``served``: the name of the one a server serves, marked."""
    paths = checkpoint_files_and_copies(directory)
    if not paths:
        return f"no checkpoints in '{directory}'"
    rows = [summarise(p) for p in paths]
    trainers = checkpoint_files(directory)
    newest = trainers[-1].name if trainers else ""
    width = max(4, *(len(r.name) for r in rows))
    lines = [f"{'file':<{width}}  version  written              images  items  validation mIoU  note"]
    for row in rows:
        notes = [n for n, on in (("served", row.name == served), ("newest", row.name == newest),
                                 (f"pin of {pinned_source(Path(row.name))}", row.name.startswith(PINNED_PREFIX)))
                 if on]
        if row.error:
            lines.append(f"{row.name:<{width}}  does not load: {row.error}")
            continue
        written = "-" if math.isnan(row.created) else time.strftime("%Y-%m-%d %H:%M:%S", time.localtime(row.created))
        miou = "-" if math.isnan(row.validation_miou) else f"{row.validation_miou:.1f}"
        lines.append(f"{row.name:<{width}}  {row.version:>7}  {written:<19}  {row.images_seen:>6}  "
                     f"{len(row.labels):>5}  {miou:>15}  {', '.join(notes)}".rstrip())
    return "\n".join(lines)
