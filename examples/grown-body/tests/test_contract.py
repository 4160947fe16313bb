from avatarbench.testing import check_method

from grown_body.method import GrownBody


def test_grown_body_keeps_the_method_contract():
    check_method(GrownBody)
