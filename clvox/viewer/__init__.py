"""The interactive viewer in the browser (``clvox view``): a local web server renders the cloth
on the OpenCL device and streams the frames to a page that moves the camera.

Layout: ``params.py`` checks requests (the frame endpoint's query, the socket's messages);
``render.py`` renders them (the scene's slices and grid, one device thread, PNG/JPEG encoding);
``server.py`` serves the page, ``/scene.json``, ``/frame.png`` and the socket; ``static/`` is the
page. It uses clvox through its public API only.

Why so:

- **aiohttp** serves HTTP and websockets from one asyncio server, with a test client that runs
  the app in-process (the tests use it), and has been kept up for a decade; it is one wheel from
  PyPI with no browser- or framework-specific parts.
- **The server renders**: the page only shows PNG/JPEG frames (it needs no WebGL and the device
  can be a remote GPU). Moving frames are JPEG, scaled down so they render in about 40 ms;
  still frames are lossless PNG at full size, the same file ``GET /frame.png`` returns.
- **Stale frames are dropped**: a tab has one slot for its newest request and one for its newest
  frame, the device renders one frame at a time, and a slow tab only slows itself.
- **Browser tests** drive Debian 12's ``chromium`` through ``chromium-driver`` and selenium:
  both come from the same Debian source package, so the driver always matches the browser, and
  nothing is downloaded at test time (playwright expects its own browser build and would have to
  be pointed at the system one, with no version match to rely on). Headless Chromium runs as
  root with ``--no-sandbox``.
"""
from .params import FrameRequest, Look, ParamError
from .render import Encoder, Frame, Renderer
from .server import Viewer, make_app, serve

__all__ = ["Encoder", "Frame", "FrameRequest", "Look", "make_app", "ParamError", "Renderer", "serve", "Viewer"]
