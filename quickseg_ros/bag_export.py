"""bag_export: a bag's camera frames as image files, and its camera_info as calibration YAML.
Plain Python (rosbags); no ROS graph.

The frames are what a team labels to score its cell on its own totes (`quickseg_score`), or
gives to `quickseg_detect`, depth and calibration included:

    bag_export cell_bag -o frames/                   every image and camera_info topic
    bag_export cell_bag -o frames/ --topics /tote_cam/image_raw --every 30 --max 50
                                                     every 30th frame of one camera, 50 at most

Each topic gets a folder named after it (/tote_cam/image_raw: frames/tote_cam_image_raw/) and
each frame a file named by its index on the topic and its header stamp
(000042_1700000000.250000000.png):
- colour and mono8 images as PNG (lossless), a compressed topic's JPEG or PNG bytes as recorded
  (no second compression);
- depth as quickseg_detect reads it: 16UC1 / mono16 as a 16-bit PNG (millimetres), 32FC1 as a
  .npy (metres);
- a camera_info topic's first message as <folder>.yaml (camera_calibration_parsers' format).

frames/frames.csv lists every file with its topic, header stamp, bag time, frame_id, encoding
and size, so that a depth frame can be paired with its colour frame. Files are written under
a temporary name and renamed, so an export killed part way leaves whole files only.

Exit status: 0 exported, 2 a bag or topic that cannot be read or an output that cannot be written.
"""
from __future__ import annotations

import contextlib
import csv
import io
import os
import sys
from dataclasses import astuple, dataclass, fields
from pathlib import Path
from typing import Optional, Sequence

import cv2
import numpy as np
from rosbags.serde import SerdeError

from .bag_io import BagError, bag_topics, read_messages, typestore
from .calibration import calibration_of, calibration_yaml
from .camera_sources import COMPRESSED_MSGTYPE, IMAGE_MSGTYPE
from .compressed_images import decode_compressed_image
from .image_conversion import image_msg_to_array, to_bgr
from .progress import Progress

CAMERA_INFO_MSGTYPE = "sensor_msgs/msg/CameraInfo"
EXPORTED_MSGTYPES = (IMAGE_MSGTYPE, COMPRESSED_MSGTYPE, CAMERA_INFO_MSGTYPE)


@dataclass(frozen=True)
class ExportedFile:
    file: str  # relative to the output folder
    topic: str
    stamp: str  # the header's, seconds.nanoseconds
    bag_time_ns: int
    frame_id: str
    encoding: str
    width: int
    height: int


@dataclass
class ExportReport:
    files: list[ExportedFile]
    skipped: dict[str, dict[str, int]]  # topic -> reason -> frames
    notes: list[str]


def topic_folder(topic: str) -> str:
    """A topic's folder name: /tote_cam/image_raw -> tote_cam_image_raw."""
    return "_".join(part for part in topic.split("/") if part) or "root"


def image_file(msg, msgtype: str) -> tuple[str, bytes, str, tuple[int, int]]:
    """(suffix, file bytes, encoding, (width, height)) of one Image or CompressedImage message;
    ValueError with the reason where it cannot be made into a file."""
    if msgtype == COMPRESSED_MSGTYPE:
        data = bytes(msg.data)
        image, encoding = decode_compressed_image(str(msg.format), data)  # refuses what does not decode
        return (".jpg" if data[:2] == b"\xff\xd8" else ".png"), data, encoding, (image.shape[1], image.shape[0])
    pixels = image_msg_to_array(msg)
    size = (pixels.shape[1], pixels.shape[0])
    if msg.encoding == "32FC1":
        buffer = io.BytesIO()
        np.save(buffer, pixels, allow_pickle=False)
        return ".npy", buffer.getvalue(), msg.encoding, size
    if msg.encoding in ("rgb8", "bgr8"):
        pixels = to_bgr(pixels, msg.encoding)
    ok, data = cv2.imencode(".png", pixels, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise ValueError(f"OpenCV could not write a {msg.encoding} image as PNG")
    return ".png", data.tobytes(), msg.encoding, size


def write_whole(path: Path, data: bytes) -> None:
    """The file under a temporary name, then renamed: whole or absent, never half written."""
    temporary = path.with_name(f".{path.name}.tmp")
    try:
        temporary.write_bytes(data)
        os.replace(temporary, path)
    except OSError:
        temporary.unlink(missing_ok=True)
        raise


def export_frames(bag: Path, output: Path, topics: Optional[Sequence[str]] = None, every: int = 1,
                  max_per_topic: Optional[int] = None, show_progress: bool = False) -> ExportReport:
    """Write the frames of ``topics`` (default: every Image, CompressedImage and CameraInfo topic)
    into ``output``; every ``every``-th frame of each topic, ``max_per_topic`` at most. A frame
    that cannot be written as a file is skipped and counted with its reason. An OSError (a full
    disk) stops the export; what it wrote is whole, and frames.csv lists it. ``show_progress``
    prints the messages read, their rate and the ETA."""
    if every < 1:
        raise ValueError(f"every must be 1 or more, got {every}")
    if max_per_topic is not None and max_per_topic < 1:
        raise ValueError(f"max_per_topic must be 1 or more, got {max_per_topic}")
    present = bag_topics(bag)  # topic -> (msgtype, count)
    if topics:
        missing = [t for t in topics if t not in present]
        if missing:
            exportable = [t for t, (msgtype, _) in sorted(present.items()) if msgtype in EXPORTED_MSGTYPES]
            raise BagError(f"bag '{bag}' has no topic {', '.join(missing)}; its image and camera_info topics: "
                           f"{', '.join(exportable) or 'none'}")
        wrong = [f"{t} ({present[t][0]})" for t in topics if present[t][0] not in EXPORTED_MSGTYPES]
        if wrong:
            raise BagError(f"not image or camera_info topics: {', '.join(wrong)}")
        chosen = list(dict.fromkeys(topics))
    else:
        chosen = sorted(t for t, (msgtype, _) in present.items() if msgtype in EXPORTED_MSGTYPES)
        if not chosen:
            raise BagError(f"bag '{bag}' has no Image, CompressedImage or CameraInfo topic")
    folders: dict[str, str] = {}
    for topic in chosen:
        other = folders.setdefault(topic_folder(topic), topic)
        if other != topic:
            raise BagError(f"topics {other} and {topic} would share the folder '{topic_folder(topic)}': "
                           "export them one at a time (--topics)")
    output = Path(output)
    output.mkdir(parents=True, exist_ok=True)  # camera_info alone writes into it directly
    for topic in chosen:
        if present[topic][0] != CAMERA_INFO_MSGTYPE:
            folder = output / topic_folder(topic)
            folder.mkdir(parents=True, exist_ok=True)
            for leftover in folder.glob(".*.tmp"):  # an export killed part way
                leftover.unlink()
    store = typestore()
    report = ExportReport([], {}, [])
    seen = dict.fromkeys(chosen, 0)  # per topic: frames read, and written
    written = dict.fromkeys(chosen, 0)
    calibrations: dict[str, object] = {}
    progress = Progress("export", sum(present[t][1] for t in chosen), "messages") if show_progress else None
    try:
        for done, message in enumerate(read_messages(bag, chosen), start=1):
            index = seen[message.topic]
            seen[message.topic] += 1
            if progress is not None:
                progress.update(done, f"{len(report.files)} files")
            if message.msgtype == CAMERA_INFO_MSGTYPE:
                _take_calibration(message, store, output, calibrations, report)
                continue
            if index % every or (max_per_topic is not None and written[message.topic] >= max_per_topic):
                continue
            try:
                msg = store.deserialize_cdr(message.data, message.msgtype)
                suffix, data, encoding, (width, height) = image_file(msg, message.msgtype)
            except (ValueError, SerdeError) as error:
                reasons = report.skipped.setdefault(message.topic, {})
                reason = f"not a readable {message.msgtype}: {error}" if isinstance(error, SerdeError) else str(error)
                reasons[reason] = reasons.get(reason, 0) + 1
                continue
            stamp = f"{int(msg.header.stamp.sec)}.{int(msg.header.stamp.nanosec):09d}"
            if stamp == "0.000000000":  # no header stamp: the bag's time names the frame
                stamp = f"{message.timestamp_ns // 10**9}.{message.timestamp_ns % 10**9:09d}"
            name = f"{topic_folder(message.topic)}/{index:06d}_{stamp}{suffix}"
            write_whole(output / name, data)
            written[message.topic] += 1
            report.files.append(ExportedFile(name, message.topic, stamp, message.timestamp_ns,
                                             str(msg.header.frame_id), encoding, width, height))
    except OSError:  # a full disk: the index of what was written, if there is room for it
        with contextlib.suppress(OSError):
            _write_index(output, report.files)
        raise
    if progress is not None:
        progress.update(progress.done, f"{len(report.files)} files", force=True)
    _write_index(output, report.files)
    return report


def _take_calibration(message, store, output: Path, calibrations: dict, report: ExportReport) -> None:
    try:
        calibration = calibration_of(store.deserialize_cdr(message.data, message.msgtype))
    except (ValueError, SerdeError) as error:
        reasons = report.skipped.setdefault(message.topic, {})
        reason = f"not a readable {message.msgtype}: {error}"
        reasons[reason] = reasons.get(reason, 0) + 1
        return
    first = calibrations.get(message.topic)
    if first is None:
        calibrations[message.topic] = calibration
        camera = topic_folder(message.topic.rsplit("/", 1)[0]) if message.topic.count("/") > 1 else "camera"
        path = output / f"{topic_folder(message.topic)}.yaml"
        write_whole(path, calibration_yaml(calibration, camera).encode())
        report.notes.append(f"{message.topic}: calibration {calibration.width}x{calibration.height} -> {path.name}")
    elif calibration != first and not any(n.startswith(f"{message.topic}: changed") for n in report.notes):
        report.notes.append(f"{message.topic}: changed during the bag; the first one was written")


def _write_index(output: Path, files: list[ExportedFile]) -> None:
    text = io.StringIO()
    writer = csv.writer(text, lineterminator="\n")
    writer.writerow([f.name for f in fields(ExportedFile)])
    writer.writerows(astuple(f) for f in files)
    output.mkdir(parents=True, exist_ok=True)
    write_whole(output / "frames.csv", text.getvalue().encode())


def main(argv=None) -> None:
    import argparse

    parser = argparse.ArgumentParser(prog="bag_export", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("bag", type=Path)
    parser.add_argument("-o", "--output", type=Path, required=True, metavar="DIR", help="where to write the files")
    parser.add_argument("--topics", nargs="+", default=None, metavar="TOPIC",
                        help="these topics only (default: every image and camera_info topic)")
    parser.add_argument("--every", type=int, default=1, metavar="N", help="every N-th frame of each topic")
    parser.add_argument("--max", type=int, default=None, metavar="N", help="at most N frames of each topic")
    options = parser.parse_args(argv)
    if options.every < 1 or (options.max is not None and options.max < 1):
        parser.error("--every and --max must be 1 or more")
    try:
        report = export_frames(options.bag, options.output, options.topics, options.every, options.max,
                               show_progress=True)
    except BagError as error:
        print(f"bag_export: {error}", file=sys.stderr)
        sys.exit(2)
    except OSError as error:
        print(f"bag_export: cannot write into '{options.output}': {error.strerror or error}; the files "
              f"written are whole, and {options.output / 'frames.csv'} lists them if there was room for it",
              file=sys.stderr)
        sys.exit(2)
    by_topic: dict[str, int] = {}
    for exported in report.files:
        by_topic[exported.topic] = by_topic.get(exported.topic, 0) + 1
    for topic, count in sorted(by_topic.items()):
        print(f"{topic}: {count} file(s) in {options.output / topic_folder(topic)}")
    for topic, reasons in sorted(report.skipped.items()):
        for reason, count in reasons.items():
            print(f"{topic}: {count} frame(s) skipped: {reason}")
    for note in report.notes:
        print(note)
    print(f"wrote {options.output / 'frames.csv'} ({len(report.files)} files)")


if __name__ == "__main__":
    main()
