"""params.yaml: the only reader of it, cut by concern.

- `sections`: one frozen dataclass per section (what a key may hold, its default);
- `experiments`: `ExperimentConfig` and where each of its keys sits (`train` / `eval` dicts);
- `parse`: the checks (types, ranges, dotted-key errors) and `load_params`;
- `stages`: what each DVC stage reads of the validated `Params`;
- `yaml_file`: the file's bytes into plain data, safely (duplicate keys, alias bombs...);
- `edit`: `s2 variant add/list`, editing params.yaml in place (import it from there);
- `splice`: an entry set as a text edit, every other byte of the file kept (used by `edit`).

Every name a caller needs is re-exported here, so `from pipeline.config import X` is the one
spelling outside this package. DVC tracks the same keys granularly (see dvc.yaml), so a stage
reads only its own section.
"""

from pipeline.config.experiments import (
    EVALUATE,
    OBS_MODES,
    SECTIONS,
    TRAIN,
    ExperimentConfig,
    Obs,
    check_experiment,
    experiment_key,
    experiment_keys,
    nest_experiment,
    section_keys,
)
from pipeline.config.parse import (
    NAME_RE,
    Label,
    check_cameras,
    check_name,
    check_prompt,
    declared_cameras,
    flag,
    load_params,
    params_or_defaults,
    parse_params,
    parse_section,
    to_dict,
)
from pipeline.config.sections import (
    BagSourceConfig,
    CacheConfig,
    DepthConfig,
    ExportConfig,
    ExportFormat,
    FeatureMethod,
    Hdf5SourceConfig,
    ImageCodec,
    LerobotSourceConfig,
    ModelRef,
    ModelsConfig,
    Params,
    RayConfig,
    SampleBagsConfig,
    SampleHdf5Config,
    SegmentConfig,
    SourceConfig,
    StorageConfig,
    TinyModelsConfig,
    VariantConfig,
)
from pipeline.config.stages import (
    AssembleStage,
    DepthStage,
    SegmentStage,
    assemble_stage,
    depth_stage,
    experiment,
    export_stage,
    segment_stage,
    source_stage,
)
from pipeline.config.yaml_file import load_yaml
from pipeline.errors import ConfigError  # `config.ConfigError`, as callers spell it

__all__ = [
    "EVALUATE",
    "NAME_RE",
    "OBS_MODES",
    "SECTIONS",
    "TRAIN",
    "AssembleStage",
    "BagSourceConfig",
    "CacheConfig",
    "ConfigError",
    "DepthConfig",
    "DepthStage",
    "ExperimentConfig",
    "ExportConfig",
    "ExportFormat",
    "FeatureMethod",
    "Hdf5SourceConfig",
    "ImageCodec",
    "Label",
    "LerobotSourceConfig",
    "ModelRef",
    "ModelsConfig",
    "Obs",
    "Params",
    "RayConfig",
    "SampleBagsConfig",
    "SampleHdf5Config",
    "SegmentConfig",
    "SegmentStage",
    "SourceConfig",
    "StorageConfig",
    "TinyModelsConfig",
    "VariantConfig",
    "assemble_stage",
    "check_cameras",
    "check_experiment",
    "check_name",
    "check_prompt",
    "declared_cameras",
    "depth_stage",
    "experiment",
    "experiment_key",
    "experiment_keys",
    "export_stage",
    "flag",
    "load_params",
    "load_yaml",
    "nest_experiment",
    "params_or_defaults",
    "parse_params",
    "parse_section",
    "section_keys",
    "segment_stage",
    "source_stage",
    "to_dict",
]
