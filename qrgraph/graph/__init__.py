"""The batch estimator: observations -> factor graph -> Solution (the only gtsam user)."""
