"""The lumped model of the stage: pure physics, no sockets, clocks or files but configs/stage.toml.

params (StageParams, ChainParams, load_model_params) · mechanics · statics · modal · relations
(the paper's relations 1–6) · criterion · kernel (numba) · timedomain (TimeDomainModel) ·
separation · calibration. See docs/model.md. Importing the package is cheap: numba compiles the
kernel lazily on the first TimeDomainModel.advance (cached on disk).
"""
