"""The documentation's environments page is generated from the Gymnasium registry: every
registered ``hj_envs/...`` id appears (a new one without an edit to the page), with the shipped
model certified for exactly its system and the fraction its certificate records."""

import importlib.util
import json
from pathlib import Path
from types import SimpleNamespace

import gymnasium as gym
import pytest

from hj_envs.envs.catalog import describe_env, env_ids
from hjr.catalog import render_page, render_table

ROOT = Path(__file__).resolve().parents[1]
THROWAWAY = "hj_envs/CatalogTestSlowCar-v0"


def _hook():
    spec = importlib.util.spec_from_file_location("envs_page", ROOT / "docs" / "hooks" / "envs_page.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def page_with_throwaway():
    """The page rendered while a throwaway id (a preset with other system parameters) is
    registered; the id is removed again afterwards."""
    assert THROWAWAY not in gym.registry
    gym.register(id=THROWAWAY, entry_point="hj_envs.envs.core:ReachabilityEnv",
                 vector_entry_point="hj_envs.envs.vector:ReachabilityVectorEnv",
                 max_episode_steps=37,
                 kwargs={"preset": "dubins3d-avoid", "system_params": {"velocity": 0.5}})
    try:
        ids = env_ids()
        yield ids, render_page(), render_table()
    finally:
        del gym.registry[THROWAWAY]
    assert THROWAWAY not in env_ids()


def test_every_registered_id_is_on_the_page(page_with_throwaway):
    ids, page, table = page_with_throwaway
    real = [i for i in ids if i != THROWAWAY]
    assert {"hj_envs/Dubins3DAvoid-v0", "hj_envs/Dubins3DReach-v0",
            "hj_envs/MultiVehicleCollision-v0", "hj_envs/RocketLanding-v0"} <= set(real)
    for env_id in ids:
        assert f"## `{env_id}`" in page, env_id
        assert f"| `{env_id}` |" in table, env_id


def test_a_new_id_appears_with_what_the_env_reports(page_with_throwaway):
    _, page, table = page_with_throwaway
    section = page.split(f"## `{THROWAWAY}`", 1)[1].split("\n## ", 1)[0]
    assert "Truncated after 37 steps." in section
    # another velocity is another system: no shipped certificate covers it
    assert "| shipped model | none" in section
    row = next(line for line in table.splitlines() if f"`{THROWAWAY}`" in line)
    assert "| none |" in row
    assert "`dubins3d-avoid with velocity=0.5`" in row


def test_info_keys_come_from_the_env():
    d = describe_env("hj_envs/Dubins3DAvoid-v0")
    env = gym.make("hj_envs/Dubins3DAvoid-v0")
    _, reset_info = env.reset(seed=0)
    *_, step_info = env.step(env.action_space.sample())
    assert d.reset_info == sorted(reset_info)
    assert d.step_info == sorted(step_info)
    assert d.max_episode_steps == env.spec.max_episode_steps


def test_shipped_fractions_are_the_certificates_records(page_with_throwaway):
    _, _, table = page_with_throwaway
    for env_id, name in [("hj_envs/Dubins3DAvoid-v0", "dubins3d-avoid"),
                         ("hj_envs/MultiVehicleCollision-v0", "multi-vehicle-collision")]:
        cert = json.loads((ROOT / "safety_filter" / "certificates" / f"{name}.json").read_text())
        val = cert["extra"]["validation"]
        row = next(line for line in table.splitlines() if f"`{env_id}`" in line)
        assert f"`{name}`" in row
        assert f"{val['recovered_fraction']:.4f} / {val['learned_fraction']:.4f}" in row


def test_the_hook_fills_the_marker_of_the_page():
    hook = _hook()
    source = (ROOT / "docs" / "environments.md").read_text()
    assert hook.MARKER in source
    page = SimpleNamespace(file=SimpleNamespace(src_uri=hook.PAGE))
    out = hook.on_page_markdown(source, page, None, None)
    assert hook.MARKER not in out
    for env_id in env_ids():
        assert f"## `{env_id}`" in out
    other = SimpleNamespace(file=SimpleNamespace(src_uri="index.md"))
    assert hook.on_page_markdown(source, other, None, None) == source
