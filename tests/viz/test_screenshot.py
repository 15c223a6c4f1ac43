"""The 3D view renders in a real browser (the README's screenshot is taken here, when asked)."""


import numpy as np
import pytest
from screenshot import main
from screenshots import screenshot_dir

FIGURE = screenshot_dir() / "viz.png"


@pytest.mark.timeout(120)  # software WebGL: about half a second a frame
def test_the_3d_view_renders_in_headless_chromium() -> None:
    import matplotlib.image

    main(FIGURE)
    pixels = matplotlib.image.imread(FIGURE)
    assert pixels.shape[0] == 640 and pixels.shape[1] == 1024
    # A drawn scene, not a blank canvas: many distinct colours.
    colours = np.unique((pixels[..., :3] * 255).astype(np.uint8).reshape(-1, 3), axis=0)
    assert len(colours) > 200
