import numpy as np

from pomona.grading import grade, size_class, size_classes


def test_bands():
    assert size_class(59.9) == "<60"
    assert size_class(60.0) == "60-65"
    assert size_class(64.99) == "60-65"
    assert size_class(72.5) == "70-75"
    assert size_class(90.0) == ">=90"
    assert size_class(float("nan")) == "unknown"
    assert size_classes()[0] == "<60" and size_classes()[-1] == ">=90"


def test_grade_counts_every_band():
    g = grade([55, 61, 62, 77, 95])
    assert list(g) == size_classes()
    assert g["<60"] == 1 and g["60-65"] == 2 and g["75-80"] == 1 and g[">=90"] == 1
    assert sum(g.values()) == 5


def test_a_band_count_is_as_uncertain_as_its_fruits_near_its_edges():
    from pomona.grading import grade_std

    rng = np.random.default_rng(5)
    d = np.array([62.5, 62.5, 72.5, 85.0, 50.0])
    s = np.array([0.1, 0.1, 1.0, 1.0, float("nan")])
    g = grade_std(d, s)
    assert list(g) == size_classes()
    assert g["60-65"] < 1e-6 and g["<60"] < 1e-6  # in mid-band: certain; no std: certain
    assert abs(g["70-75"] - np.sqrt(0.9876 * 0.0124)) < 1e-3  # 72.5 +- 1: 2.5 std from edges
    assert abs(g["80-85"] - 0.5) < 1e-9 and abs(g["85-90"] - 0.5) < 1e-9  # on the edge
    # the stated std of a count holds: true diameters drawn about the measured ones
    d = rng.uniform(60, 90, 400)
    s = rng.uniform(0.5, 4.0, 400)
    want = np.array(list(grade_std(d, s).values()))
    counts = np.array([list(grade(d + s * rng.standard_normal(400)).values()) for _ in range(400)])
    assert np.allclose(counts.std(axis=0), want, rtol=0.15, atol=0.3)
