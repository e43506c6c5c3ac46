import atexit
import os
import shutil
import tempfile

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("HF_DATASETS_OFFLINE", "1")
if "HF_DATASETS_CACHE" not in os.environ:  # LeRobotDataset's Arrow cache: out of the user's home, gone after the run
    _hf_cache = tempfile.mkdtemp(prefix="armdata-hf-datasets-")
    os.environ["HF_DATASETS_CACHE"] = _hf_cache
    atexit.register(shutil.rmtree, _hf_cache, ignore_errors=True)


@pytest.fixture(autouse=True, scope="module")
def _one_torch_thread():
    """Every test runs torch on one thread, as the closed loop and the benchmarks' latency tables act: tiny models
    are as fast, reductions do not depend on the thread count, and a shared 2-core machine cannot oversubscribe."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)
