"""The shard store: PANDORA episodes as a LeRobot v3.0 dataset.

Modules: :mod:`~pandora_data.dataset.layout` (the on-disk format, its one owner),
:mod:`~pandora_data.dataset.writer`, :mod:`~pandora_data.dataset.reader`,
:mod:`~pandora_data.dataset.stats`, :mod:`~pandora_data.dataset.splits` (song-level splits) and
:mod:`~pandora_data.dataset.validate`. ``pandora_data.shards`` re-exports this API.
"""

from pandora_data.dataset.layout import (
    ALIGNED_MIDI_B64_KEY,
    DATA_PATH,
    EPISODES_PATH,
    INFO_PATH,
    META_FILES,
    ROBOT_TYPE,
    STATS_PATH,
    TASKS_PATH,
)
from pandora_data.dataset.reader import ShardReader
from pandora_data.dataset.splits import split_of
from pandora_data.dataset.validate import info, validate
from pandora_data.dataset.writer import build_from_workdir, write_dataset

__all__ = [
    "ALIGNED_MIDI_B64_KEY", "DATA_PATH", "EPISODES_PATH", "INFO_PATH", "META_FILES", "ROBOT_TYPE",
    "STATS_PATH", "TASKS_PATH", "ShardReader", "build_from_workdir", "info", "split_of",
    "validate", "write_dataset",
]
