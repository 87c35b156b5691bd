"""The speech-to-blendshape model, runtime side: ONNX inference, smoothing, metrics, baseline, basis.

Nothing in this package imports torch except `animaface.controller.model.train`, which is only
imported by the commands that train or export. A robot runs the model with onnxruntime alone.
"""
