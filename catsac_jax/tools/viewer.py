"""A self-contained HTML viewer of a Brax trajectory: Brax's own viewer (its JS modules from the
installed brax package) with three.js, lil-gui, pako and es-module-shims inlined, so the page
works offline and as a single file (Brax's template loads them from CDNs).

The four libraries come from the npm registry at pinned versions, checked against pinned
SHA-256 digests: `python -m catsac_jax.tools.viewer fetch` (run by `make install`) puts them in
ASSETS_DIR; nothing is downloaded when a page is made.
"""

from __future__ import annotations

import base64
import hashlib
import html
import json
import os
import re
import shutil
import subprocess
import sys
import tarfile
import tempfile
import zlib
from dataclasses import dataclass

ASSETS_ENV = "CATSAC_JAX_VIEWER_ASSETS"


@dataclass(frozen=True)
class Asset:
    name: str  # file name in ASSETS_DIR
    package: str  # npm spec, pinned
    sha256: str  # of the npm tarball
    member: str  # the file inside the tarball


ASSETS = (
    Asset("three.module.js", "three@0.150.1",
          "d80de4da248b91ec3d7de3e3ba1c58f83414ecbad697035335abe0f2066d8fa9",
          "package/build/three.module.js"),
    Asset("OrbitControls.js", "three@0.150.1",
          "d80de4da248b91ec3d7de3e3ba1c58f83414ecbad697035335abe0f2066d8fa9",
          "package/examples/jsm/controls/OrbitControls.js"),
    Asset("lil-gui.esm.js", "lil-gui@0.18.0",
          "a7a083de09d33f931fb413915d080dd47ddab3ce07a17070aa2eece5f2a1728a",
          "package/dist/lil-gui.esm.js"),
    Asset("pako.min.js", "pako@2.1.0",
          "49fedc8866b4abfc8e71dc7fe75ad4ef1ff1ac9601b0642cff88ee5bf2338709",
          "package/dist/pako.min.js"),
    Asset("es-module-shims.js", "es-module-shims@1.6.3",
          "a30c7f5b41d3143b5a41a84814508746c33b12fc67df64d169f405b2f94b048b",
          "package/dist/es-module-shims.js"),
)
BRAX_MODULES = ("viewer.js", "animator.js", "selector.js", "system.js")


class AssetsMissing(RuntimeError):
    """The pinned JS libraries are not in ASSETS_DIR; the message says how to fetch them."""


def assets_dir() -> str:
    """Where the fetched libraries live: $CATSAC_JAX_VIEWER_ASSETS, else inside the Python
    environment (so `make clean` removes them with it)."""
    return os.environ.get(ASSETS_ENV) or os.path.join(sys.prefix, "share", "catsac_jax", "viewer")


def fetch(directory: str | None = None) -> str:
    """`npm pack` each pinned package, check its digest, extract the files ASSETS names."""
    directory = directory or assets_dir()
    os.makedirs(directory, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        for package in sorted({a.package for a in ASSETS}):
            subprocess.run(["npm", "pack", package, "--silent", "--pack-destination", tmp],
                           check=True, stdout=subprocess.DEVNULL)
        for asset in ASSETS:
            name, version = asset.package.rsplit("@", 1)
            tarball = os.path.join(tmp, f"{name}-{version}.tgz")
            with open(tarball, "rb") as fh:
                digest = hashlib.sha256(fh.read()).hexdigest()
            if digest != asset.sha256:
                raise RuntimeError(f"{asset.package}: tarball digest {digest} is not the pinned "
                                   f"{asset.sha256}")
            with tarfile.open(tarball) as tar, open(os.path.join(directory, asset.name + ".tmp"),
                                                    "wb") as out:
                shutil.copyfileobj(tar.extractfile(asset.member), out)
            os.replace(os.path.join(directory, asset.name + ".tmp"), os.path.join(directory, asset.name))
    return directory


def check_assets() -> None:
    """AssetsMissing (saying how to fetch them) unless every pinned library is in place."""
    _read_assets()


def _read_assets() -> dict[str, str]:
    directory = assets_dir()
    missing = [a.name for a in ASSETS if not os.path.isfile(os.path.join(directory, a.name))]
    if missing:
        raise AssetsMissing(f"the viewer's JS libraries are not in {directory} (missing "
                            f"{', '.join(missing)}): run `make install` or "
                            "`python -m catsac_jax.tools.viewer fetch`")
    out = {}
    for asset in ASSETS:
        with open(os.path.join(directory, asset.name), encoding="utf-8") as fh:
            out[asset.name] = fh.read()
    return out


def _brax_modules() -> dict[str, str]:
    """Brax's viewer modules, their relative imports made bare (a data: URL has no base)."""
    import brax

    js = os.path.join(os.path.dirname(brax.__file__), "visualizer", "js")
    out = {}
    for name in BRAX_MODULES:
        with open(os.path.join(js, name), encoding="utf-8") as fh:
            out[name] = re.sub(r"from\s+'\./(\w+)\.js'", r"from 'brax/\1.js'", fh.read())
    return out


def _data_url(source: str) -> str:
    return "data:text/javascript;base64," + base64.b64encode(source.encode("utf-8")).decode("ascii")


def _inline_script(source: str) -> str:
    return source.replace("</script", "<\\/script")  # never end the element early


def page(system_json: str, title: str) -> str:
    """The HTML page for `brax.io.json.dumps(sys, states)`, needing nothing from the network.

    When the viewer has been built, `<body data-viewer="ready">`; an uncaught error or rejected
    promise sets `data-error` instead (what the browser test reads)."""
    assets = _read_assets()
    brax_js = _brax_modules()
    imports = {
        "three": _data_url(assets["three.module.js"]),
        "three/addons/controls/OrbitControls.js": _data_url(assets["OrbitControls.js"]),
        "lilgui": _data_url(assets["lil-gui.esm.js"]),
        **{f"brax/{name}": _data_url(source) for name, source in brax_js.items()},
    }
    system = base64.b64encode(zlib.compress(system_json.encode("utf-8"))).decode("ascii")
    return f"""<!DOCTYPE html>
<html>
<head>
<meta charset="utf-8">
<title>{html.escape(title)}</title>
<style>
  body {{ margin: 0; padding: 0; font-family: sans-serif; }}
  #brax-viewer {{ height: 100vh; width: 100vw; overflow: hidden; }}
</style>
<script>
  window.addEventListener("error", (e) => {{ document.documentElement.dataset.error = String(e.message); }});
  window.addEventListener("unhandledrejection", (e) => {{
    document.documentElement.dataset.error = String(e.reason); }});
</script>
<script>{_inline_script(assets["es-module-shims.js"])}</script>
<script type="importmap">{json.dumps({"imports": imports})}</script>
<script>{_inline_script(assets["pako.min.js"])}</script>
</head>
<body>
<div id="brax-viewer"></div>
<script type="module">
  import {{Viewer}} from "brax/viewer.js";
  const packed = Uint8Array.from(atob("{system}"), (c) => c.charCodeAt(0));
  const system = JSON.parse(new TextDecoder("utf-8").decode(pako.inflate(packed)));
  new Viewer(document.getElementById("brax-viewer"), system);
  document.body.dataset.viewer = "ready";
</script>
</body>
</html>
"""


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv != ["fetch"]:
        print("usage: python -m catsac_jax.tools.viewer fetch   (the pinned JS libraries, from npm)",
              file=sys.stderr)
        return 2
    try:
        print(f"viewer libraries in {fetch()}")
    except (OSError, subprocess.CalledProcessError, RuntimeError) as err:
        print(f"error: could not fetch the viewer's JS libraries: {err}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
