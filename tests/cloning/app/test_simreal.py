"""Fig. 5 statistics and chart (cloning.app.simreal) against scipy / the Wilson formula."""

import numpy as np

from cloning.app.simreal import agreement_rows, simreal_chart
from cloning.evaluate.stats import wilson_interval


def test_agreement_rows_and_chart(tmp_path):
    from scipy.stats import fisher_exact

    counts = {("AF", 0, "nominal sim"): (30, 100), ("AF", 0, "reality proxy"): (3, 10),
              ("AF", 0, "calibrated sim"): (80, 100), ("AF", 1, "reality proxy"): (0, 10)}
    rows = {(r["terrain"], r["world"]): r for r in agreement_rows(counts)}
    nominal, calibrated = rows[(0, "nominal sim")], rows[(0, "calibrated sim")]
    assert np.allclose(nominal["wilson"], wilson_interval(30, 100))
    assert np.isclose(nominal["fisher_p_vs_proxy"], fisher_exact([[30, 70], [3, 7]])[1])
    assert nominal["difference_inside_both_intervals"] and not calibrated["difference_inside_both_intervals"]
    assert "fisher_p_vs_proxy" not in rows[(0, "reality proxy")]
    path = simreal_chart(list(rows.values()), str(tmp_path / "f.png"))
    assert open(path, "rb").read(8) == b"\x89PNG\r\n\x1a\n"


def test_fit_markdown_errors_against_the_hidden_truth():
    from cloning.app.simreal import fit_markdown
    from emu_mjx import RobotParams

    nominal = RobotParams()
    truth = {**nominal.to_dict(), "wheel_radius": 0.08, "motor_torque": 2 * nominal.motor_torque}
    fit = lambda method, theta, n: {"method": method, "params": ["wheel_radius", "motor_torque"],  # noqa: E731
                                    "theta": theta, "loss": 1.5, "history": [{"rollouts": n, "wall_s": 3.0}]}
    summary = {"hidden_truth": {"robot": truth},
               "fits": [fit("adam", [0.084, truth["motor_torque"]], 640), fit("cem", [0.076, 0.5 * truth["motor_torque"]], 5120)]}
    lines = fit_markdown(summary)
    radius = next(line for line in lines if line.startswith("| wheel_radius"))
    torque = next(line for line in lines if line.startswith("| motor_torque"))
    assert "(+5.0 %)" in radius and "(-5.0 %)" in radius
    assert "(+0.0 %)" in torque and "(-50.0 %)" in torque
    assert any("| cem | 1.500 | 5,120 | 3 |" in line for line in lines)
