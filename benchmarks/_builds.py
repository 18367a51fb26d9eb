"""The sampler's builds beyond its population, shared by the benchmarks that test bodies outside
the training range (``measurements.py``'s agreement and continuity, ``fitting.py``'s extremes)."""

from springjax.population import WEIGHT_MAX, SamplerSettings

EXTREMES = {
    "heaviest": SamplerSettings(weight=(WEIGHT_MAX, 0.01)),
    "thinnest": SamplerSettings(weight=(0.0, 0.01)),
    "tallest": SamplerSettings(height=(1.0, 0.01)),
    "shortest": SamplerSettings(height=(0.0, 0.01)),
}
