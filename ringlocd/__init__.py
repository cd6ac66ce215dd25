"""ringlocd: ring-marker localisation for CT-guided percutaneous puncture.

The package is layered so that the architecture shows in the folders:

- ``ringlocd`` (this folder): the pure core. Facts (ring geometry, quality modes, frame types),
  the recording format and, later, the localisation stages. No camera, clock or network inside.
- ``ringlocd.drivers`` (``drivers/``): one camera contract and its backends (sim, replay, oak).
- ``ringlocd.service`` (``service/``): the daemon shell that owns threads, time and Zenoh.
"""

__version__ = "0.1.0"
