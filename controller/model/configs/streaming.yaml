# The default live model: causal dilated convs over log-mel + GRU (~235k parameters).
# It emits frame k after hearing 4 frames (40 ms) past it: algorithmic latency
# = 40 ms lookahead + 10 ms hop + compute. CPU-friendly: about 1 s per epoch per 45 utterances.
model:
  arch: streaming
  lookahead_frames: 4
  lead_frames: 0          # e.g. 2 to predict 20 ms ahead of the sound, hiding part of the servo latency
  streaming:
    channels: 128
    hidden: 128
    kernel: 3
    dilations: [1, 2, 4]
    dropout: 0.2
    close_from_jaw: true  # mouthClose = (a closure output) · jawOpen: lips that shut when the net is sure
loss:
  blendshape_weight: 1.0
  vertex_weight: 0.005    # the blendshape paper's vertex loss through the lip-and-jaw basis: holds the jaw and chin
  aperture_weight: 1.0e-3 # lip gap (mm through the basis): the closures a plain blendshape MSE averages away
  closed_boost: 25.0      # frames whose reference lips are closed weigh this much more in the gap term
train:
  lr: 1.0e-3
  batch_size: 16
  max_epochs: 40
  patience: 6
  crop_frames: 300        # 3 s crops
  warmup_frames: 30
  seed: 0
  threads: 2
  val_every: 10
  augment_vtlp: 0.1       # warp each crop's mel axis by 1 ± 0.1: each voice stands in for longer and shorter vocal tracts
  ema: 0.998              # validate, keep and export the moving average of the weights (steadier on unheard voices)
