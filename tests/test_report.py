"""report.html: report.md rendered by markdown-it-py, its PNGs embedded, its animations beside it."""

import re

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from koop.report import report_html  # noqa: E402

MD = """# koop demo report

## The answer

1. **Does MPC suppress shedding?** With Deep Koopman: suppresses (lift ratio 0.036 <= 0.2).
2. **The P-law:** 0.4 v(d*)/U at d*/2 and 2 d*: does not suppress.
3. Prediction: `koop evaluate --limits` gives the floor.
4. Four & five < six.
5. **Cost:** 17.0 min.

![MPC lift](mpc/lift.png)

| controller | lift ratio |
|---|---|
| MPC, Deep Koopman | **0.036** |

![animation](anim.gif)

![never drawn](missing.png)
"""


def test_the_answer_is_an_ordered_list_code_survives_pngs_are_embedded_gifs_linked(tmp_path):
    (tmp_path / "mpc").mkdir()
    fig = plt.figure(figsize=(1, 1))
    fig.savefig(tmp_path / "mpc" / "lift.png")
    plt.close(fig)
    (tmp_path / "anim.gif").write_bytes(b"GIF89a")
    html = report_html(MD, tmp_path)
    (ol,) = re.findall(r"<ol>(.*?)</ol>", html, re.S)
    assert ol.count("<li>") == 5 and "<strong>Does MPC suppress shedding?</strong>" in ol
    assert "<code>koop evaluate --limits</code>" in html  # a code span survives (backticks are Markdown)
    assert "Four &amp; five &lt; six" in html and "lift ratio 0.036 &lt;= 0.2" in html  # escaped once
    assert "v(d*)/U at d*/2 and 2 d*" in html  # an asterisk after a letter is not emphasis
    assert html.count("<table>") == 1 and "<td><strong>0.036</strong></td>" in html
    assert re.search(r'<img src="data:image/png;base64,[A-Za-z0-9+/=]{100,}" alt="MPC lift">', html)
    assert '<img src="anim.gif" alt="animation">' in html  # animations stay beside the report
    assert "missing.png" not in html  # an image whose file is not there is dropped
    assert html.startswith("<!doctype html>") and html.rstrip().endswith("</html>")
