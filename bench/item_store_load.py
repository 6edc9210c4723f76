"""Benchmark: how fast ItemStore.load_all brings a whole teaching session into RAM, and how
long a whole store takes to export as an item archive and to restore from it.

Creates a store of ITEMS x VIEWS synthetic 640x480 records in a temp folder (smooth
gradients, shapes and mild sensor noise, so file sizes are close to real camera frames),
then times load_all at full size and scaled down, the export and the restore into an empty
store (with the longest an item's transaction held the store's write lock, which a live
annotator waits on), and writes bench/results/item_store.md. The files are still in the page
cache right after writing, so loading measures decoding, not the disk; the restore's fsyncs
do reach the disk.

    .venv/bin/python bench/item_store_load.py [--items 40] [--views 120] [--single-thread] [--keep DIR]
"""
from __future__ import annotations

import argparse
import contextlib
import shutil
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

from quickseg_ros.item_archive import Archive, export_items, import_items
from quickseg_ros.item_store import AnnotatedRecord, ItemStore

HEIGHT, WIDTH = 480, 640


def item_background(item: int) -> np.ndarray:
    rng = np.random.default_rng(item)
    y, x = np.mgrid[0:HEIGHT, 0:WIDTH].astype(np.float32)
    low, high = rng.uniform(0, 120, 3), rng.uniform(120, 255, 3)
    t = (x / WIDTH * 0.7 + y / HEIGHT * 0.3)[..., None]
    return (low + (high - low) * t).astype(np.uint8)


def synthetic_record(item: int, view: int, background: np.ndarray, noise: np.ndarray) -> AnnotatedRecord:
    rng = np.random.default_rng(item * 1000 + view)
    image = background.copy()
    for _ in range(6):  # clutter on the platform
        colour = tuple(int(c) for c in rng.integers(0, 256, 3))
        centre = tuple(int(c) for c in rng.integers(0, (WIDTH, HEIGHT)))
        cv2.circle(image, centre, int(rng.integers(10, 60)), colour, -1)
    # The item: an ellipse turning with the platform.
    angle = view * 360.0 / 120
    axes = (int(60 + item % 5 * 15), int(40 + item % 3 * 10))
    centre = (WIDTH // 2, HEIGHT // 2)
    colour = tuple(int(c) for c in np.random.default_rng(item).integers(0, 256, 3))
    cv2.ellipse(image, centre, axes, angle, 0, 360, colour, -1)
    shift = int(rng.integers(0, noise.shape[0] - HEIGHT))
    image = cv2.add(image, noise[shift:shift + HEIGHT])  # sensor noise, without new random numbers
    mask = np.zeros((HEIGHT, WIDTH), np.uint8)
    cv2.ellipse(mask, centre, axes, angle, 0, 360, 255, -1)
    x, y, w, h = cv2.boundingRect(mask)
    return AnnotatedRecord(image=image, mask=mask, mask_box=(x, y, w, h), tutor_box=(x - 2, y - 2, w + 4, h + 4),
                           final_box=(x, y, w, h), fusion_rule="box_m", label=f"item_{item:02d}",
                           camera=f"cam{view % 5}", stamp=float(view), mask_score=0.9, box_score=0.8)


def fill_store(root: Path, items: int, views: int) -> float:
    noise = np.random.default_rng(0).integers(0, 4, (HEIGHT * 2, WIDTH, 3), dtype=np.uint8)
    started = time.perf_counter()
    with ItemStore(root) as store, ThreadPoolExecutor(4) as pool:  # encoding runs outside the store's lock
        for item in range(items):
            background = item_background(item)
            list(pool.map(lambda view: store.add(synthetic_record(item, view, background, noise)), range(views)))
    return time.perf_counter() - started


def megabytes_on_disk(root: Path) -> float:
    return sum(p.stat().st_size for p in root.rglob("*") if p.is_file()) / 1e6


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--items", type=int, default=40)
    parser.add_argument("--views", type=int, default=120)
    parser.add_argument("--single-thread", action="store_true", help="also time load_all with one thread")
    parser.add_argument("--keep", type=Path, help="fill this folder once and keep it (reruns skip the filling)")
    parser.add_argument("--out", type=Path, default=Path(__file__).resolve().parent / "results" / "item_store.md")
    args = parser.parse_args()
    table = []
    folder = args.keep or Path(tempfile.mkdtemp(prefix="item_store_bench_"))
    records = args.items * args.views
    try:
        with ItemStore(folder) as store:
            stored = len(store)
        if stored not in (0, records):
            raise SystemExit(f"{folder} holds {stored} records, not {records}: use another --keep folder")
        if not stored:
            fill_seconds = fill_store(folder, args.items, args.views)
            print(f"filled {records} records in {fill_seconds:.1f} s ({records / fill_seconds:.0f} records/s)")
        size = megabytes_on_disk(folder)
        print(f"{size:.0f} MB on disk, {size / records * 1000:.0f} kB per record")
        runs = [("load_all()", None, None), ("load_all(max_size=320)", 320, None)]
        if args.single_thread:
            runs.append(("load_all(), 1 thread", None, 1))
        print(f"{'call':<26} {'threads':>7} {'records':>8} {'MB on disk':>10} {'MB in RAM':>9} "
              f"{'seconds':>8} {'records/s':>9}")
        for name, max_size, threads in runs:
            with ItemStore(folder, load_threads=threads) as store:
                started = time.perf_counter()
                loaded = store.load_all(max_size=max_size)
                seconds = time.perf_counter() - started
                ram = sum(r.image.nbytes + r.mask.nbytes for r in loaded) / 1e6
                assert len(loaded) == records, f"loaded {len(loaded)} of {records}"
                print(f"{name:<26} {store.load_threads:>7} {len(loaded):>8} {size:>10.0f} {ram:>9.0f} "
                      f"{seconds:>8.1f} {len(loaded) / seconds:>9.0f}")
                table.append(f"| `{name}` | {store.load_threads} | {len(loaded)} | {size:.0f} | {ram:.0f} | "
                             f"{seconds:.1f} | {len(loaded) / seconds:.0f} |")
                del loaded
        archive_table, longest_item_s = archive_rows(folder, records)
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text("\n".join([
            "# Item store: loading a whole teaching session into RAM, exporting and restoring it", "",
            f"{args.items} items x {args.views} views of 640x480 synthetic records (images JPEG q95, masks PNG), "
            "files in the page cache (decoding, not the disk, is measured). Produced by "
            "`python bench/item_store_load.py`.", "",
            "| call | threads | records | MB on disk | MB in RAM | seconds | records/s |",
            "|---|---|---|---|---|---|---|", *table, "",
            "The whole store as an item archive (`quickseg_items export`), then restored from it into an empty "
            "store (`quickseg_items import --restore`: every view checked and decoded first, then each item in "
            "one transaction, its files fsynced):", "",
            "| call | records | MB | seconds | records/s |", "|---|---|---|---|---|", *archive_table, "",
            f"The longest an item's transaction held the store's write lock: {longest_item_s:.2f} s "
            f"({args.views} views); a live annotator's next record waits that long at most.", ""]))
        print(f"wrote {args.out}")
    finally:
        if not args.keep:
            shutil.rmtree(folder, ignore_errors=True)


def archive_rows(folder: Path, records: int) -> tuple[list[str], float]:
    """Export the store to an archive beside it and restore that into an empty store: table rows,
    and the longest single item's import (the write lock's hold)."""
    work = Path(tempfile.mkdtemp(prefix="item_archive_bench_"))
    rows = []
    try:
        with ItemStore(folder) as store:
            started = time.perf_counter()
            report = export_items(store, work / "all.tar")
            seconds = time.perf_counter() - started
        megabytes = report.size_bytes / 1e6
        print(f"export: {records} records, {megabytes:.0f} MB in {seconds:.1f} s")
        rows.append(f"| `export_items` | {records} | {megabytes:.0f} | {seconds:.1f} | {records / seconds:.0f} |")
        longest = 0.0
        with Archive(work / "all.tar") as archive, ItemStore(work / "restored") as restored:
            write_transaction = restored._write_transaction

            @contextlib.contextmanager
            def timed_transaction():  # held from BEGIN IMMEDIATE to COMMIT: what other writers wait for
                nonlocal longest
                began = time.perf_counter()
                with write_transaction():
                    yield
                longest = max(longest, time.perf_counter() - began)

            restored._write_transaction = timed_transaction
            started = time.perf_counter()
            imported = import_items(restored, archive, restore=True)
            seconds = time.perf_counter() - started
            added = sum(item.added for item in imported)
            assert added == records and len(restored) == records, f"restored {added} of {records}"
        print(f"restore: {added} records in {seconds:.1f} s, the longest item {longest:.2f} s")
        rows.append(f"| `import_items(restore=True)` | {added} | {megabytes:.0f} | {seconds:.1f} | "
                    f"{added / seconds:.0f} |")
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return rows, longest


if __name__ == "__main__":
    main()
