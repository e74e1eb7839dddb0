//! Converters from upstream checkpoints to scoreflow model files.
