"""Episodes in rerun: `armdata view DATASET` (datasets) and the logger that policy rollouts reuse.

    scene.py     the scene rebuilt from an env config; per-frame poses by forward kinematics (MuJoCo only)
    episode.py   EpisodeData: one episode's arrays, from a dataset or a rollout
    dataset.py   read episodes of a dataset on disk (pyarrow, PyAV), without LeRobot's decoding
    logger.py    EpisodeData -> rerun entities + the default blueprint; Recording (.rrd file or viewer)
    view.py      the `armdata view` command

rerun-sdk is an optional extra (`pip install 'armdata[viz]'`): only `logger` and `view` import it, and a missing
install fails there with that hint; the modules exported here work without it.
"""

from armdata.viz.dataset import ArmDataset
from armdata.viz.episode import EncodedVideo, EpisodeData
from armdata.viz.scene import ArmScene

__all__ = ["ArmDataset", "ArmScene", "EncodedVideo", "EpisodeData"]
