"""The bag importer: ROS1 / ROS2 bags, one per episode, resampled to a fixed rate.

With `pipeline.samples.bags`, the only user of rosbags in the pipeline. Cut by concern:
`files` (what counts as a bag, episode names, staging storage files; no rosbags), `reading`
(opening bags, reading messages, refusing damaged ones), `streams` (each role's topic and
connections), `fields` (message fields as state / action vectors), `images` (decoding and
sizing frames), `clocks` (header or log time, invalid stamps), `resample` (the fixed-rate grid;
pure Python), `episode` (one bag into one episode), `frames` (aligned frames into the store),
`importer` (the import), `info` (`s2 bags info`).
"""

from pipeline.sources.bags.episode import EpisodeReport
from pipeline.sources.bags.files import Bag, find_bags
from pipeline.sources.bags.images import decode_image, parse_size
from pipeline.sources.bags.importer import BagImportReport, check_config, import_bags
from pipeline.sources.bags.info import bag_info

__all__ = [
    "Bag",
    "BagImportReport",
    "EpisodeReport",
    "bag_info",
    "check_config",
    "decode_image",
    "find_bags",
    "import_bags",
    "parse_size",
]
