"""What a side panel of the viewer is: a viz.parts.Part whose GUI goes into a folder of its own.

Why a protocol rather than code in the viewer: the viewer's render loop, its --follow reloads
and its shutdown reach every part the same way, so a panel is one module and one entry in
viz.panels.PANELS, and the viewer never learns what a panel draws."""

from __future__ import annotations

from viz.parts import Part


class Panel(Part):
    title = ""  # the folder's label; also how tests find a panel (Viewer.panel(title))
