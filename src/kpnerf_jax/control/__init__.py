"""Image-goal MPC: the cross-entropy method (`cem`) and the batched closed loop (`mpc`)."""
