"""The state layout (fusion/_layout.py) against the layout written out by hand."""

import numpy as np

from needlefuse.fusion import VARIANT_CONFIGS, FilterConfig
from needlefuse.fusion import _kernels as K
from needlefuse.fusion._filter import columns_of, consts_of
from needlefuse.fusion._layout import layout_of
from tests._synthetic import NEEDLE


def test_the_planar_kf_us_layout_by_hand():
    c = FilterConfig()  # order 1, tip load, biases
    lay = layout_of(c, 1)
    assert lay.names == ("q0_n_per_m", "q1_n_per_m", "tip_n", "bias_fy_n", "bias_mx_nm")
    np.testing.assert_array_equal(lay.cols(), [[K.COL_POLY, K.COL_POLY, K.COL_TIP, K.COL_BIAS_FY,
                                                K.COL_BIAS_MX], [0, 1, 0, 0, 0], [0, 0, 0, 0, 0]])
    x0, p0 = lay.prior()
    sig = [c.prior_sigma_q_n_per_m] * 2 + [c.prior_sigma_tip_n, c.prior_sigma_bias_fy_n,
                                           c.prior_sigma_bias_mx_nm]
    np.testing.assert_array_equal(x0, np.zeros(5))
    np.testing.assert_array_equal(p0, np.diag(np.array(sig) ** 2))
    q = lay.process_noise()
    rq, rt = c.rw_q_n_per_m_per_sqrt_m**2, c.rw_tip_n_per_sqrt_m**2
    np.testing.assert_array_equal(q[0], [rq, rq, rt, 0.0, 0.0])
    np.testing.assert_array_equal(q[1], [rq * c.rw_time_fraction, rq * c.rw_time_fraction,
                                         rt * c.rw_time_fraction, c.rw_bias_fy_n_per_sqrt_s**2,
                                         c.rw_bias_mx_nm_per_sqrt_s**2])
    assert q.shape == (2, 5)
    np.testing.assert_array_equal(lay.indices("loads"), [0, 1, 2])
    np.testing.assert_array_equal(lay.indices("bias"), [3, 4])


def test_the_two_plane_layout_with_a_template_by_hand():
    c = FilterConfig()
    lay = layout_of(c, 2, True)
    assert lay.names == ("q0_n_per_m_y", "q1_n_per_m_y", "tip_n_y", "q0_n_per_m_x", "q1_n_per_m_x",
                         "tip_n_x", "bias_fy_n", "bias_mx_nm", "bias_fx_n", "bias_my_nm",
                         "template_nm_y", "template_nm_x")
    tip = K.COL_TIP_NEEDLE if c.tip_in_needle_frame else K.COL_TIP
    np.testing.assert_array_equal(lay.cols()[0], [0, 0, tip, 0, 0, tip, K.COL_BIAS_FY, K.COL_BIAS_MX,
                                                  K.COL_BIAS_FX, K.COL_BIAS_MY, K.COL_TEMPLATE,
                                                  K.COL_TEMPLATE])
    np.testing.assert_array_equal(lay.cols()[2], [0, 0, 0, 1, 1, 1, 0, 0, 1, 1, 0, 1])
    q = lay.process_noise()
    assert q.shape == (3, 12)
    rr, rt = c.rw_q_n_per_m_per_sqrt_rad**2, c.rw_tip_n_per_sqrt_rad**2
    np.testing.assert_array_equal(q[2], [rr, rr, rt, rr, rr, rt, 0, 0, 0, 0, 0, 0])
    _, p0 = lay.prior()
    assert p0[8, 8] == c.prior_sigma_bias_fy_n**2 and p0[11, 11] == c.prior_sigma_template_nm**2
    np.testing.assert_array_equal(lay.indices("loads", K.PLANE_X), [3, 4, 5])
    np.testing.assert_array_equal(lay.indices("template"), [10, 11])


def test_the_config_and_the_kernels_read_the_one_layout():
    for cfg in (VARIANT_CONFIGS["kf"], VARIANT_CONFIGS["kf-us"], FilterConfig(order=2)):
        for planes, tpl in ((1, False), (2, False), (2, True)):
            lay = layout_of(cfg, planes, tpl)
            assert cfg.state_names(planes, tpl) == lay.names and cfg.n_states_of(planes, tpl) == lay.n
            np.testing.assert_array_equal(columns_of(cfg, planes, tpl), lay.cols())
            c = consts_of(NEEDLE, cfg, planes, 0.02 if tpl else None)
            np.testing.assert_array_equal(c.p0, lay.prior()[1])
            np.testing.assert_array_equal(c.qdiag[: lay.process_noise().shape[0]], lay.process_noise())
