# The blendshape paper's decoder and loss on the project's log-mel features instead of wav2vec 2.0:
# trainable on a CPU, for comparison with the default streaming model.
model:
  arch: transformer
  encoder: {kind: mel}
  transformer: {d_model: 64, heads: 4, layers: 1, ff: 128, styles: 8, period: 25, align_window: 2,
                teacher_forcing: true}
loss: {blendshape_weight: 0.01, vertex_weight: 1.0, basis: null}
train: {lr: 1.0e-3, batch_size: 8, max_epochs: 40, patience: 6, crop_frames: 300, warmup_frames: 0, val_every: 10}
