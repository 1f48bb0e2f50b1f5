"""The public API: every name in ``__all__`` of jaxfusion, its public subpackages and calib is
importable and public, and the README's code and the names it mentions work."""

import importlib
import pathlib
import re

import pytest

import jaxfusion as jf

README = pathlib.Path(__file__).resolve().parents[2] / "README.md"
PACKAGES = ["jaxfusion", "jaxfusion.core", "jaxfusion.indoor", "jaxfusion.underwater", "jaxfusion.replay",
            "jaxfusion.eval", "jaxfusion.io", "jaxfusion.viz", "jaxfusion.codes", "calib"]
ROOTS = {"jaxfusion": "jaxfusion", "jf": "jaxfusion", "calib": "calib"}


def _readme():
    return README.read_text(encoding="utf-8")


def _python_blocks():
    return re.findall(r"^```python\n(.*?)^```", _readme(), flags=re.S | re.M)


def _dotted_names():
    """Every ``jaxfusion.x.y`` / ``jf.x`` / ``calib.x`` inside backticks (a call's arguments dropped)."""
    names = []
    for span in re.findall(r"`([^`\n]+)`", _readme()):
        for root, rest in re.findall(r"(?<![\w.])(jaxfusion|jf|calib)((?:\.[A-Za-z_]\w*)+)", span):
            if f"{root}{rest}" not in names:
                names.append(f"{root}{rest}")
    return names


def _resolve(dotted):
    """Import the longest module prefix of ``dotted`` and getattr the rest; raises if it fails."""
    root, *parts = dotted.split(".")
    parts = [ROOTS[root], *parts]
    for k in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:k]))
        except ImportError:
            continue
        for attr in parts[k:]:
            obj = getattr(obj, attr)
        return obj
    raise ImportError(dotted)


@pytest.mark.parametrize("package", PACKAGES)
def test_every_name_in_all_is_importable_and_public(package):
    mod = importlib.import_module(package)
    names = mod.__all__
    assert len(names) > 0
    assert len(set(names)) == len(names), sorted(n for n in set(names) if names.count(n) > 1)
    missing = [n for n in names if not hasattr(mod, n)]
    assert missing == [], f"{package}.__all__ names what it does not define: {missing}"
    private = [n for n in names if n.startswith("_") and n != "__version__"]
    assert private == [], f"{package}.__all__ exports private names: {private}"
    star = {}
    exec(f"from {package} import *", star)
    assert set(names) <= set(star)


def test_top_level_all_has_no_underscore_name_but_the_version():
    assert [n for n in jf.__all__ if n.startswith("_")] == ["__version__"]
    assert isinstance(jf.__version__, str)


def test_readme_has_a_python_example():
    assert len(_python_blocks()) >= 1


@pytest.mark.parametrize("index", range(len(_python_blocks())))
def test_readme_python_block_runs(index, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # anything the example writes lands in a temporary folder
    code = _python_blocks()[index]
    exec(compile(code, f"README.md python block {index}", "exec"), {"__name__": "__readme__"})


def test_readme_dotted_name_resolver_finds_names_and_rejects_unknown_ones():
    # the resolver the next test relies on: modules, attributes, both roots, and failures
    assert _resolve("jf.make_grid") is jf.make_grid
    assert _resolve("jaxfusion.io.log").__name__ == "jaxfusion.io.log"
    assert _resolve("jaxfusion.core.models.LeeSonarModel") is jf.LeeSonarModel
    with pytest.raises(AttributeError, match="no_such_name"):
        _resolve("jaxfusion.core.no_such_name")
    with pytest.raises(AttributeError, match="_replay"):
        _resolve("jaxfusion._replay.replay")
    assert "jf.step" in _dotted_names() and "calib.udacity_reference_map" in _dotted_names()


def test_every_dotted_name_in_the_readme_resolves_to_a_public_path():
    names = _dotted_names()
    assert len(names) > 5
    bad = []
    for name in names:
        try:
            _resolve(name)
        except (ImportError, AttributeError) as e:
            bad.append(f"{name}: {e}")
    private = [n for n in names if any(p.startswith("_") for p in n.split(".")[1:])]
    assert bad == [] and private == [], (bad, private)


@pytest.mark.parametrize("name", ["core", "indoor", "underwater", "replay", "eval", "io", "viz", "sim", "codes"])
def test_no_top_level_name_shadows_a_subpackage(name):
    import importlib

    import jaxfusion

    mod = importlib.import_module(f"jaxfusion.{name}")
    assert getattr(jaxfusion, name) is mod, f"jaxfusion.{name} is {getattr(jaxfusion, name)!r}, not the subpackage"
