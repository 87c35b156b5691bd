# The speaker-agnostic paper, Seq2seq: bidirectional GRU encoder, GRU decoder with dot-product attention,
# decoder state initialised from the encoder; MSE, Adam 1e-3, early stopping.
model:
  arch: seq2seq
  encoder: {kind: mel}
  seq2seq: {hidden: 128, attention_window: null, teacher_forcing: 0.5}
train: {lr: 1.0e-3, batch_size: 8, max_epochs: 40, patience: 6, crop_frames: 200, warmup_frames: 0, val_every: 10}
