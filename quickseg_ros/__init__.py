"""quickseg_ros: quick instance detection and segmentation of novel items for a picking cell."""
import os as _os
import sys as _sys

__version__ = "0.1.0"

# Installed from PyPI wheels, the virtual environment itself is the ament prefix (it holds
# share/ament_index); a sourced ROS workspace sets AMENT_PREFIX_PATH and is left alone.
if not _os.environ.get("AMENT_PREFIX_PATH") and _os.path.isdir(_os.path.join(_sys.prefix, "share", "ament_index")):
    _os.environ["AMENT_PREFIX_PATH"] = _sys.prefix
