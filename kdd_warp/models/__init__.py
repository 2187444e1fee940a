"""TCKDD (KPConv encoder-decoder), its input pyramid, losses, keypoint selection and training."""
