"""The Taichi runtime: the front end's memoized source excerpts equal Taichi's own, error messages too."""

import pytest
import taichi as ti
from taichi.lang.ast import ast_transformer_utils as utils

from taichi_cfd.lattice import Q, W


def test_every_memoized_source_excerpt_equals_taichi_s_own(taichi, monkeypatch):
    """Build a kernel with static unrolls and a list comprehension (what the solver's kernels use):
    each excerpt the memo returns, whether computed now or already cached, is the string Taichi formats."""
    memo = utils.ASTTransformerContext.get_pos_info
    assert memo.memoized
    calls = []

    def checked(self, node):
        got = memo(self, node)
        assert got == memo.original(self, node)
        calls.append(got)
        return got

    monkeypatch.setattr(utils.ASTTransformerContext, "get_pos_info", checked)
    f = ti.field(ti.f32, shape=(Q, 8))

    @ti.kernel
    def fill():
        for j in range(8):
            v = ti.Vector([W[k] * (j + 1) for k in ti.static(range(Q))])
            for k in ti.static(range(Q)):
                if k % 2 == 0:
                    f[k, j] = v[k]
                else:
                    f[k, j] = -v[k]

    fill()
    assert len(calls) > len(set(calls)) > 5  # the unrolls visit the same places again
    assert f[2, 3] == pytest.approx(4 * W[2]) and f[1, 0] == pytest.approx(-W[1])


def test_a_kernel_error_still_points_at_its_line(taichi):
    f = ti.field(ti.f32, shape=4)

    @ti.kernel
    def bad():
        for i in range(4):
            f[i] = undefined_name  # noqa: F821

    with pytest.raises(ti.TaichiCompilationError) as e:
        bad()
    text = str(e.value)
    assert "f[i] = undefined_name" in text and "^" * len("undefined_name") in text


def test_the_memoized_source_lookups_give_inspect_s_lines_and_a_fresh_list_each_time(taichi):
    from taichi.lang import _wrap_inspect, kernel_impl

    from taichi_cfd import kernels

    lines, memo = kernel_impl.getsourcelines, kernel_impl.getsourcefile
    assert lines.memoized and memo.memoized
    fn = kernels.Kernels.step_one  # a kernel the solver builds
    first, second = lines(fn), lines(fn)
    assert first == _wrap_inspect.getsourcelines(fn) == second and first[0] is not second[0]
    first[0].append("changed")  # a caller that edits its list leaves the memo as it was
    assert lines(fn) == second and memo(fn) == _wrap_inspect.getsourcefile(fn)
