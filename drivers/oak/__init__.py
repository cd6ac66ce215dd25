"""The OAK-D Pro driver (``oak://``): depthai 3.x behind a thin backend boundary, plus USB health.

- ``backend.py``: the boundary. Everything the driver needs from depthai, as a small protocol,
  so tests put a fake there (the real one is ``depthai_backend.py``, the only module importing
  depthai).
- ``settings.py``: quality mode -> stereo and camera settings.
- ``camera.py``: the driver logic (illumination switching, discarding frames in flight, depth
  averaging, rebuilds, fault mapping) behind the camera contract.
- ``usb.py``: Movidius devices seen through pyusb: speed, permissions, port path, reset.
"""
