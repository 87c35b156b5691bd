# The speaker-agnostic paper, FeedForward ("ff_avc"-like on our log-mel): a GRU over a fixed window of audio
# features around each frame, then an MLP; MSE loss, Adam 1e-3, early stopping on validation,
# every 10th utterance validates; Savitzky-Golay smoothing at inference (runtime default).
model:
  arch: feedforward
  encoder: {kind: mel}
  feedforward: {past_frames: 12, future_frames: 6, hidden: 128, mlp: 256, dropout: 0.1}
train: {lr: 1.0e-3, batch_size: 16, max_epochs: 40, patience: 6, crop_frames: 200, warmup_frames: 0, val_every: 10}
