"""The API reference documents the whole public surface."""

import re
from pathlib import Path

import ehs_jax as ej

ROOT = Path(__file__).resolve().parents[1]
SEMI_PUBLIC = {"io", "internal"}  # modules documented for the experiments, not re-exported by ehs_jax


def test_every_public_name_is_in_the_api_reference_and_nothing_else():
    documented = re.findall(r"^::: ehs_jax\.(\w+)\s*$", (ROOT / "docs" / "api.md").read_text(), flags=re.M)
    assert len(documented) == len(set(documented)), "a name is documented twice"
    assert not set(ej.__all__) - set(documented), f"public but undocumented: {sorted(set(ej.__all__) - set(documented))}"
    stray = set(documented) - set(ej.__all__) - SEMI_PUBLIC
    assert not stray, f"documented but not public: {sorted(stray)}"
