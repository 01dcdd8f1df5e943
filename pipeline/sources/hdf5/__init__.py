"""The HDF5 importer: robomimic-schema files (RoboCasa's, robosuite's, LIBERO's) into a store.

The only user of h5py in the pipeline (with the sample writer, `pipeline.samples.hdf5`). Cut by
concern: `access` (typed accessors that name what a file holds when it is not what is
expected), `layout` (what robomimic's groups and attributes mean), `plan` (what an import will
write, checked across every demo before anything is written), `importer` (the import itself).
"""

from pipeline.sources.hdf5.importer import Hdf5ImportReport, import_hdf5
from pipeline.sources.hdf5.layout import demo_order

__all__ = ["Hdf5ImportReport", "demo_order", "import_hdf5"]
