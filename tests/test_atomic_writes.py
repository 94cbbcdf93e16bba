"""Files written whole, also by several threads into one new folder at once.

The objects of a frame run on threads (`estimate_scene`) and the benchmark's hypothesis cache
writes one file per object: the write probe had one name per process, so one thread removed
another's probe and the benchmark's SIFT runs stopped with "cannot write to ...".
"""

from concurrent.futures import ThreadPoolExecutor

from app.core.io import atomic_write_bytes


def test_threads_writing_into_one_new_folder_all_succeed(tmp_path):
    folder = tmp_path / "cache" / "lmo-like"

    def write(i):
        atomic_write_bytes(folder / f"{i}.bin", bytes([i % 256]) * 1000)

    with ThreadPoolExecutor(8) as ex:
        list(ex.map(write, range(400)))
    files = sorted(folder.iterdir())
    assert len(files) == 400 and all(f.read_bytes() == bytes([int(f.stem) % 256]) * 1000 for f in files)
