"""The simulated speckle camera: scene geometry, ray-cast rendering, and the ``sim://`` driver."""
