"""Schema-v1 zarr stores: reading (`reader`, with its checks and the store's `identity`),
writing (`writer`: shards written once, whole, committed by one rename), how each array is
coded (`codecs`), what a store holds file by file (`manifest`: completeness, content id), the
rules for outputs (`outputs`: --force, locks, partial folders) and the per-episode statistics
(`stats`). Everything that opens or writes a store goes through here.
"""

from pipeline.store import manifest
from pipeline.store.reader import Store
from pipeline.store.writer import StoreWriter, write_parts

__all__ = ["Store", "StoreWriter", "manifest", "write_parts"]
