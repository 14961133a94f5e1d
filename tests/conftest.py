from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO.parent / "shared" / "data"
CALISCOPE = SHARED_DATA / "caliscope" / "post_optimization"


@pytest.fixture(scope="session")
def caliscope_dir() -> Path:
    if not (CALISCOPE / "config.toml").exists():
        pytest.skip(f"real data not present at {CALISCOPE}")
    return CALISCOPE


@pytest.fixture(scope="session")
def gl_ctx():
    from appliance.render.gl import create_context

    return create_context()


@pytest.fixture(scope="session")
def rig5():
    from appliance.sim.rigs import sim_rig

    return sim_rig(["left"])


@pytest.fixture(scope="session")
def sim5(rig5, gl_ctx):
    from appliance.sim import Renderer, Simulator

    return Simulator(rig5, Renderer(640, 480, ctx=gl_ctx))
