//! Intensity normalisation (robust percentiles, histogram matching). TODO: registration issue (#4).
