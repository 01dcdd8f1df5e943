"""What each DVC stage reads: its part of the validated `Params`, handed to its library function.

A stage reads only the keys dvc.yaml lists for it, so DVC's granular params tracking is also
the invalidation rule: a selection here and its stage's `params:` list in dvc.yaml name the
same keys. A name missing from its section (`segment@nope`) is one error listing the known.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from pipeline.config.experiments import ExperimentConfig
from pipeline.config.parse import short
from pipeline.config.sections import (
    CacheConfig,
    DepthConfig,
    ExportConfig,
    ModelsConfig,
    Params,
    RayConfig,
    SegmentConfig,
    SourceConfig,
    VariantConfig,
)
from pipeline.errors import ConfigError


@dataclass(frozen=True)
class DepthStage:
    """depth@<source>: `depth.*` and the depth model (dvc.yaml lists exactly those keys)."""

    depth: DepthConfig
    models: ModelsConfig
    ray: RayConfig
    cache: CacheConfig = field(default_factory=CacheConfig)  # where results are kept: no DVC key


@dataclass(frozen=True)
class SegmentStage:
    """segment@<variant>: the variant's prompt and cameras, `segment.*`, detector, segmenter."""

    variant: str
    prompt: str
    cameras: list[str] | None
    segment: SegmentConfig
    models: ModelsConfig
    ray: RayConfig
    cache: CacheConfig = field(default_factory=CacheConfig)  # where results are kept: no DVC key


@dataclass(frozen=True)
class AssembleStage:
    """assemble@<variant>: the variant (its name, prompt and cameras, for the record)."""

    variant: str
    prompt: str
    cameras: list[str] | None


def _variant(params: Params, name: str, origin: str) -> VariantConfig:
    if name not in params.variants:
        known = ", ".join(params.variants) or "none defined"
        raise ConfigError(f"{origin}: no variant {short(name)} under variants (known: {known})")
    return params.variants[name]


def depth_stage(params: Params) -> DepthStage:
    return DepthStage(params.depth, params.models, params.ray, params.cache)


def segment_stage(params: Params, variant: str, origin: str = "params.yaml") -> SegmentStage:
    v = _variant(params, variant, origin)
    return SegmentStage(
        variant, v.prompt, v.cameras, params.segment, params.models, params.ray, params.cache
    )


def assemble_stage(params: Params, variant: str, origin: str = "params.yaml") -> AssembleStage:
    v = _variant(params, variant, origin)
    return AssembleStage(variant, v.prompt, v.cameras)


def experiment(params: Params, name: str, origin: str = "params.yaml") -> ExperimentConfig:
    """train@<name> and evaluate@<name>: the experiment's section (its variant must exist)."""
    if name not in params.experiments:
        known = ", ".join(params.experiments) or "none defined"
        raise ConfigError(f"{origin}: no experiment {name!r} under experiments (known: {known})")
    return params.experiments[name]


def source_stage(params: Params, source: str, origin: str = "params.yaml") -> SourceConfig:
    if source not in params.sources:
        known = ", ".join(params.sources) or "none defined"
        raise ConfigError(f"{origin}: no source {short(source)} under sources (known: {known})")
    return params.sources[source]


def export_stage(params: Params, name: str, origin: str = "params.yaml") -> ExportConfig:
    """export@<name>: the export's section (its variant checked to exist at parse)."""
    if name not in params.exports:
        known = ", ".join(params.exports) or "none defined"
        raise ConfigError(f"{origin}: no export {short(name)} under exports (known: {known})")
    return params.exports[name]
