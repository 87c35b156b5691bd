# The shipped model since issue 19 (speech in real rooms): the `streaming` config with a
# speech-presence output that multiplies the whole face (one confident unit rests the mouth in a
# pause, a noise, music), trained on a corpus of the `rooms` augmentation profile (real recorded
# noise, simulated rooms, padded silences with breaths and clicks, non-speech utterances:
# `animaface data synth --augment-profile rooms`, docs/data.md). Same size and speed as `streaming`
# but for one more output row: 235 317 parameters.
model:
  arch: streaming
  lookahead_frames: 4
  lead_frames: 0
  streaming:
    channels: 128
    hidden: 128
    kernel: 3
    dilations: [1, 2, 4]
    dropout: 0.2
    close_from_jaw: true
    presence: true          # face × P(speech now): trained by loss.presence_weight on the corpus's phone times
loss:
  blendshape_weight: 1.0
  vertex_weight: 0.005
  aperture_weight: 1.0e-3
  closed_boost: 25.0
  presence_weight: 0.02   # BCE of the presence output against the frames whose phone is not a silence
train:
  lr: 1.0e-3
  batch_size: 16
  max_epochs: 16          # mix75 was best at epoch 16 of 22: a run of two shared cores stops there
  patience: 6
  crop_frames: 300
  warmup_frames: 30
  seed: 0
  threads: 2
  val_every: 10
  augment_vtlp: 0.1
  ema: 0.998
