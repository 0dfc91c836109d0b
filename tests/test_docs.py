"""The user's guide: the site builds in strict mode, its pages stay short, every example on them runs, and a
browser sees every image load.

Examples: every fenced ``bash`` / ``python`` block on a user page (``docs/`` less ``docs/notes/``, and the
README's blocks other than its set-up commands and its Python example, which ``.ci/run`` and
``tests/test_api.py`` run) is executed in a fresh folder holding the repository's ``configs``. An HTML comment
on the line before a block marks it: ``<!-- test: slow -->`` runs it only in the slow layer (anything that runs
the demo, a study, a campaign or training on the quick config), ``<!-- test: skip (reason) -->`` never (the
set-up commands themselves, a cluster's address).
"""

from __future__ import annotations

import functools
import http.server
import json
import os
import re
import shutil
import subprocess
import sys
import threading
import urllib.parse
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DOCS = ROOT / "docs"
BIN = Path(sys.executable).parent
SETUP = [
    'python3 -m venv .venv && . .venv/bin/activate && pip install torch==2.13.0 -e . && koop demo --config '
    'configs/quick.toml',
    'python3 -m venv .venv && . .venv/bin/activate && pip install torch==2.13.0 -e ".[test]" && python -m pytest -q',
]
FENCE = re.compile(r"(?:^<!-- test: (?P<mark>[^>]*?) -->\n)?^```(?P<lang>bash|python)\n(?P<code>.*?)^```$", re.M | re.S)


def user_pages() -> list[Path]:
    return sorted(p for p in DOCS.rglob("*.md") if "notes" not in p.relative_to(DOCS).parts)


def examples():
    out = []
    for page in [*user_pages(), ROOT / "README.md"]:
        text = page.read_text()
        for m in FENCE.finditer(text):
            code, mark = m.group("code"), (m.group("mark") or "")
            if page.name == "README.md" and (code.strip() in SETUP or m.group("lang") == "python"):
                continue  # .ci/run runs the set-up command, tests/test_api.py the Python example
            line = text[:m.start("code")].count("\n")
            rel = page.relative_to(ROOT)
            marks = [pytest.mark.slow] if mark.startswith("slow") else []
            if mark.startswith("skip"):
                marks = [pytest.mark.skip(reason=f"{rel}:{line}: {mark}")]
            out.append(pytest.param(m.group("lang"), code, id=f"{rel}:{line}", marks=marks))
    return out


@functools.cache
def site(tmp_root: str) -> Path:
    out = Path(tmp_root) / "site"
    env = {**os.environ, "NO_MKDOCS_2_WARNING": "1"}
    r = subprocess.run([str(BIN / "mkdocs"), "build", "--strict", "-q", "-f", str(ROOT / "mkdocs.yml"), "-d", str(out)],
                       cwd=ROOT, capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-6000:]
    return out


@pytest.fixture(scope="module")
def built(tmp_path_factory) -> Path:
    if shutil.which("mkdocs", path=str(BIN)) is None:
        pytest.fail('mkdocs is not installed: pip install -e ".[docs]" (the test extra has it)')
    return site(str(tmp_path_factory.mktemp("docs")))


def test_the_site_builds_strict_with_every_page_in_nav(built):
    # --strict fails on a broken link, a missing anchor or a page left out of nav (mkdocs.yml: validation)
    assert (built / "index.html").exists() and (built / "reference/api/index.html").exists()
    sim = (built / "reference/cli/sim/index.html").read_text()
    assert "koop sim" in sim and "--base-flow" in sim  # generated from the Typer app
    api = (built / "reference/api/index.html").read_text()
    assert "run_episode" in api and "run_study" in api


def test_every_command_has_a_generated_reference_page():
    from koop.cli_reference import markdown, top_level

    pages = {p.stem for p in (DOCS / "reference/cli").glob("*.md")} - {"index"}
    assert pages == set(top_level())
    for name in pages:
        assert (DOCS / "reference/cli" / f"{name}.md").read_text().strip() == f"<!-- koop-cli {name} -->"
    assert "`--steady`" in markdown("sim")


def test_user_pages_are_short_and_the_readme_has_a_figure_and_the_setup():
    long = {str(p.relative_to(ROOT)): n for p in user_pages() if (n := len(p.read_text().splitlines())) > 400}
    assert not long, long
    readme = (ROOT / "README.md").read_text()
    assert len(readme.splitlines()) <= 150
    images = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", readme)
    assert images and all((ROOT / i).is_file() for i in images), images
    for command in SETUP:
        assert f"```bash\n{command}\n```" in readme
    assert SETUP[1].split("&& ", 2)[2] in (ROOT / ".ci/run").read_text()  # .ci/run: the venv, then the rest as is


@pytest.mark.parametrize("lang,code", examples())
def test_the_example_runs(lang, code, tmp_path):
    (tmp_path / "configs").symlink_to(ROOT / "configs")
    env = {**os.environ, "PATH": f"{BIN}{os.pathsep}{os.environ.get('PATH', '')}", "PYTHONPATH": str(ROOT)}
    cmd = ["bash", "-euo", "pipefail", "-c", code] if lang == "bash" else [sys.executable, "-c", code]
    r = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, env=env, timeout=7200)
    assert r.returncode == 0, (r.stdout[-2000:], r.stderr[-4000:])


# --- a browser looks at it ---------------------------------------------------------------------------------------

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
PROBE = """<!doctype html><html><body><pre id="result">pending</pre><script>
const page = new URLSearchParams(location.search).get("page");
const frame = document.createElement("iframe");
frame.style.width = "1200px"; frame.style.height = "900px";
frame.onload = () => {
  const doc = frame.contentDocument, t0 = Date.now();
  const check = () => {
    const imgs = [...doc.images];
    if (imgs.some(i => !i.complete) && Date.now() - t0 < 8000) { setTimeout(check, 100); return; }
    document.getElementById("result").textContent = JSON.stringify({
      title: doc.title, images: imgs.map(i => [i.getAttribute("src"), i.naturalWidth]),
      styled: getComputedStyle(doc.body).fontFamily, sheets: doc.styleSheets.length});
  };
  check();
};
frame.src = page;
document.body.appendChild(frame);
</script></body></html>"""


def look(folder: Path, page: str, tmp_path: Path) -> dict:
    """Open ``page`` (a path under ``folder``) in headless Chromium over HTTP; what its images did."""
    (folder / "_probe.html").write_text(PROBE)
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(folder))
    server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    handler.log_message = lambda *a: None
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        url = f"http://127.0.0.1:{server.server_port}/_probe.html?page={urllib.parse.quote('/' + page)}"
        r = subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                            "--disable-background-networking", "--disable-component-update", "--disable-sync",
                            f"--user-data-dir={tmp_path / 'chromium'}", "--virtual-time-budget=20000", "--dump-dom",
                            url], capture_output=True, text=True, timeout=120)
    finally:
        server.shutdown()
        server.server_close()
    m = re.search(r'<pre id="result">(.*?)</pre>', r.stdout, re.S)
    assert m and m.group(1) != "pending", r.stdout[-2000:] + r.stderr[-2000:]
    import html

    return json.loads(html.unescape(m.group(1)))


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install -y chromium)")
def test_a_browser_sees_the_index_and_a_command_page_with_every_image(built, tmp_path):
    index = look(built, "index.html", tmp_path)
    assert index["images"] and all(w > 0 for _, w in index["images"]), index
    assert index["sheets"] > 0 and index["title"].startswith("koop"), index
    cmd = look(built, "reference/cli/mpc/index.html", tmp_path)
    assert "koop mpc" in cmd["title"] and all(w > 0 for _, w in cmd["images"]), cmd
    results = look(built, "results/index.html", tmp_path)
    assert len(results["images"]) >= 1 and all(w > 0 for _, w in results["images"]), results


@pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install -y chromium)")
def test_a_browser_sees_every_image_of_a_report_html(tmp_path):
    """koop demo's report.html as ``koop.report.report_html`` writes it: its PNG embedded, its GIF beside it."""
    from koop.report import report_html

    run = tmp_path / "run"
    (run / "mpc").mkdir(parents=True)
    shutil.copy(DOCS / "figures/demo_mpc_lift.png", run / "mpc/lift.png")
    shutil.copy(DOCS / "figures/paper_chirp_vorticity.gif", run / "anim.gif")
    md = "# koop demo report\n\n1. **Does MPC suppress shedding?** suppresses.\n\n![MPC lift](mpc/lift.png)\n\n![anim](anim.gif)\n"
    (run / "report.html").write_text(report_html(md, run))
    seen = look(run, "report.html", tmp_path)
    assert len(seen["images"]) == 2 and all(w > 0 for _, w in seen["images"]), seen
