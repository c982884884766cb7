"""The Qt desktop app (``polarfuse gui``): model, worker, widget.

Layers, after pymeasure's: the controllers in :mod:`app.gui.controllers` and the child bench in
:mod:`app.gui.simbench` are plain Python on threads and import no Qt; :mod:`app.gui.bridge` is the
one adapter that turns their events into Qt signals on the GUI thread; the widgets in
``app/gui/*_page.py`` only show state and call the same library functions the command line calls.
"""
