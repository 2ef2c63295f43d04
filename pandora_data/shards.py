"""The shard store's public API under its historical name; the code is :mod:`pandora_data.dataset`.

``from pandora_data import shards`` (the CLI, benchmarks, tests) keeps working while the writer,
reader, stats, splits and validator live in one module each in that package.
"""

from pandora_data.dataset import *  # noqa: F403
from pandora_data.dataset import __all__  # noqa: F401
