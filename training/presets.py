"""The named training presets, as data: for each preset and kind of observation, the fields
of :class:`training.model.ModelConfig` and :class:`training.trainer.TrainConfig` that differ
from those dataclasses' defaults (the one home of every other value).

- ``paper``: the paper's settings (section 3 and table A1). Vectors: the mountain car's MLP of
  2 x 20 and 4 states, Adam 1e-4, batch 32 x 100. Pixels: car racing's 16 states, MLP 128, the
  conv VAE of table A1, batch 32 x 15. The warehouse robot: 128 states, an LSTM cell of 400
  read out linearly, batch 128 x 10 (the paper gives Adam but no rate: 1e-4, as its other
  tasks). GPU-scale on pixels: one racing step (32 x 15 frames, forward and backward) takes
  6 to 9 s on two CPU cores.
- ``cpu``: for 2 CPU cores. Vectors: the paper's model with Adam at 3e-3 instead of 1e-4 (in
  10 minutes, about 6,500 steps, 1e-4 leaves the unobserved velocity half learned, MLP probe
  R^2 0.45 to 0.75; 3e-3 learns it, 0.95). Pixels: narrower convolutions, half the batch,
  Adam at 3e-4.
- ``debug``: tiny and fast, for tests.

Imports nothing, so the command line can list the presets without torch.
"""

VECTOR, PIXELS, WAREHOUSE_PIXELS = "vector", "pixels", "warehouse-pixels"

#: TrainConfig.lr_schedule's values: a constant rate, or cosine annealing to 0 over the steps
LR_SCHEDULES = ("constant", "cosine")
#: TrainConfig.precision's values: float32 throughout, or the networks' products in bfloat16
PRECISIONS = ("fp32", "bf16")

#: preset -> observation kind -> (ModelConfig overrides, TrainConfig overrides)
PRESETS: dict[str, dict[str, tuple[dict, dict]]] = {
    "paper": {
        VECTOR: ({"state_size": 4, "hidden_size": 20, "hidden_layers": 2}, {}),
        PIXELS: ({"state_size": 16, "hidden_size": 128, "hidden_layers": 1,
                  "decoder_base_channels": 16},
                 {"batch_size": 32, "sequence_length": 15}),
        WAREHOUSE_PIXELS: ({"state_size": 128, "hidden_size": 400, "hidden_layers": 0,
                            "recurrent_size": 400, "encoder_hidden": 0},
                           {"batch_size": 128, "sequence_length": 10}),
    },
    "cpu": {
        VECTOR: ({"state_size": 4, "hidden_size": 20, "hidden_layers": 2},
                 {"learning_rate": 3e-3}),
        PIXELS: ({"state_size": 16, "hidden_size": 128, "hidden_layers": 1,
                  "encoder_channels": (8, 16, 32, 64, 64), "decoder_channels": (64, 32, 16, 8)},
                 {"batch_size": 16, "sequence_length": 15, "learning_rate": 3e-4}),
    },
    "debug": {
        VECTOR: ({"state_size": 4, "hidden_size": 16, "hidden_layers": 1},
                 {"batch_size": 8, "sequence_length": 10, "steps": 50, "log_every": 10,
                  "checkpoint_every": 20, "learning_rate": 1e-3}),
        PIXELS: ({"state_size": 4, "hidden_size": 16, "hidden_layers": 1, "image_size": 16,
                  "encoder_channels": (4, 8), "decoder_channels": (8, 4), "encoder_hidden": 16},
                 {"batch_size": 4, "sequence_length": 5, "steps": 20, "log_every": 5,
                  "checkpoint_every": 10, "learning_rate": 1e-3}),
    },
}
