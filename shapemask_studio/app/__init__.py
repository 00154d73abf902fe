"""ShapeMask Studio, the desktop app (PySide6 + pyvistaqt): the only package that imports Qt.

Modules: ``document`` (the painting model, no Qt), ``overlays`` (what the
canvases draw, no Qt), ``canvas``, ``view3d``, ``panels``, ``main_window``,
``workers`` (all slow work), ``__main__`` (the ``shapemask-studio`` command).
This file imports nothing, so that the Qt-free modules load without Qt.
"""
