# The blendshape paper: wav2vec 2.0 base encoder (fine-tuned, CNN feature extractor frozen) + cross-modal
# transformer decoder (causal self-attention over past blendshapes, cross-attention to audio,
# speaker-style embedding), autoregressive; loss 0.01 * blendshape MSE + 1.0 * vertex MSE through
# the blendshape basis; Adam 1e-4, batch size 1, 100 epochs. Set encoder.checkpoint to a local
# wav2vec 2.0 base state_dict. This is a GPU-sized run; it is documented, not run here.
model:
  arch: transformer
  encoder: {kind: wav2vec2, preset: base, checkpoint: null, freeze: feature_extractor}
  transformer: {d_model: 64, heads: 4, layers: 1, ff: 128, styles: 8, period: 25, align_window: 2,
                teacher_forcing: false}
loss: {blendshape_weight: 0.01, vertex_weight: 1.0, basis: null}
train: {lr: 1.0e-4, batch_size: 1, max_epochs: 100, patience: 10, crop_frames: null, warmup_frames: 0,
        val_every: 10}
