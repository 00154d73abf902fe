"""Qt-free core: body space, masks, networks, inference, skeleton, measurements, scans, export."""
