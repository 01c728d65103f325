"""Progress bars that go to stderr and can be silenced with ``KMPC_PROGRESS=0``."""
import os

from tqdm import tqdm


def progress(iterable, desc="", total=None):
    disable = os.environ.get("KMPC_PROGRESS", "1") == "0"
    return tqdm(iterable, desc=desc, total=total, disable=disable, leave=False, mininterval=2.0)
