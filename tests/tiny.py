"""The tiny sizes the end-to-end tests share: 8 training scenes, 32 anchors, a 32-wide model, one CPU worker."""
TINY_DATA = ["--data.n_train", "8", "--data.n_val", "2", "--data.n_test", "2", "--data.anchor_sizes", "32"]
TINY_MODEL = ["--model.n_anchors", "32", "--model.d_model", "32", "--model.n_heads", "2", "--model.n_layers", "1",
              "--model.d_ffn", "64", "--model.cnn_channels", "8", "16", "16", "32"]
TINY = TINY_DATA + TINY_MODEL + ["--batch_size", "4", "--workers", "1", "--device", "cpu"]
