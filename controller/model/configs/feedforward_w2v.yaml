# The speaker-agnostic paper, "ff_w2v": FeedForward over wav2vec 2.0 (base) features. Set encoder.checkpoint to a
# local state_dict of torchaudio's wav2vec2 base (no hub here; see docs/model.md). Frozen encoder,
# as the paper used wav2vec features as inputs.
model:
  arch: feedforward
  encoder: {kind: wav2vec2, preset: base, checkpoint: null, freeze: all}
  feedforward: {past_frames: 12, future_frames: 6, hidden: 128, mlp: 256, dropout: 0.1}
train: {lr: 1.0e-3, batch_size: 8, max_epochs: 40, patience: 6, crop_frames: 200, warmup_frames: 0, val_every: 10}
