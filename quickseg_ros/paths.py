"""Where the package's installed files are: config/ YAML files and the shipped data."""
from __future__ import annotations

from pathlib import Path

PACKAGE_DIR = Path(__file__).resolve().parent
SOURCE_ROOT = PACKAGE_DIR.parent


def config_file(name: str) -> Path:
    """config/<name> from the source tree (a checkout or editable install), else from the
    installed share folder (a colcon install)."""
    candidates = [SOURCE_ROOT / "config" / name]
    try:
        from ament_index_python.packages import get_package_share_directory

        candidates.append(Path(get_package_share_directory("quickseg_ros")) / "config" / name)
    except Exception:  # not in an ament index (or no AMENT_PREFIX_PATH): source tree only
        pass
    for path in candidates:
        if path.is_file():
            return path
    raise FileNotFoundError(f"config file '{name}' not found in {', '.join(str(c.parent) for c in candidates)}")


def data_home() -> Path:
    """Where the nodes keep the item store and the child's checkpoints unless told otherwise:
    $QUICKSEG_HOME, else ~/.quickseg."""
    import os

    return Path(os.environ.get("QUICKSEG_HOME") or Path.home() / ".quickseg")


def file_in_folder(folder: Path, name, what: str) -> Path:
    """``folder / name`` for a file name read from a file a user gave (a labels file, a scene's
    json), which must not become a path unchecked: ValueError where it is empty, absolute, or
    climbs out of the folder ('..')."""
    from pathlib import PurePosixPath, PureWindowsPath

    if not isinstance(name, str) or not name.strip():
        raise ValueError(f"{what}: the file name is empty or not a string: {name!r}")
    for flavour in (PurePosixPath(name), PureWindowsPath(name)):
        if flavour.is_absolute() or flavour.drive or ".." in flavour.parts:
            raise ValueError(f"{what}: '{name}' is not a file name inside '{folder}' "
                             "(absolute, or climbs out with '..')")
    return Path(folder) / PurePosixPath(name.replace("\\", "/"))
