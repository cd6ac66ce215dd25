"""The OpenIGTLink bridge (``ringlocd igtl``): ring poses from Zenoh to 3D Slicer and PLUS.

``messages`` turns poses and health into OpenIGTLink messages (pyigtl's wire format), ``server``
fans them out to TCP clients from one thread, ``bridge`` is the process that joins the two.
"""
