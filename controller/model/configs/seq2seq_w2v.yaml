# The speaker-agnostic paper, "s2s_w2v": Seq2seq over frozen wav2vec 2.0 base features (set encoder.checkpoint).
model:
  arch: seq2seq
  encoder: {kind: wav2vec2, preset: base, checkpoint: null, freeze: all}
  seq2seq: {hidden: 128, attention_window: null, teacher_forcing: 0.5}
train: {lr: 1.0e-3, batch_size: 4, max_epochs: 40, patience: 6, crop_frames: 200, warmup_frames: 0, val_every: 10}
