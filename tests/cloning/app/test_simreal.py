"""Fig. 5 statistics and chart (cloning.app.simreal) against scipy / the Wilson formula."""

import numpy as np
import pytest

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


def test_terrains_are_chosen_nearest_each_target_rate_once_each():
    from cloning.app.simreal import choose_terrains

    assert choose_terrains([0.0, 0.5, 0.95, 0.3, 0.7, 0.1]) == [2, 4, 3, 5]
    assert choose_terrains([0.5, 0.5, 0.5, 0.5]) == [0, 1, 2, 3]  # ties to the lower index, none twice
    with pytest.raises(ValueError, match="3 candidates cannot give 4 terrains"):
        choose_terrains([0.1, 0.2, 0.3])


@pytest.mark.parametrize("rate, n, rn", [(0.5, 300, 10), (0.2, 100, 30), (0.97, 300, 10)])
def test_a_perfect_simulators_pass_probability_matches_sampling(rate, n, rn):
    from cloning.app.simreal import inside_both_intervals, perfect_sim_pass_probability

    rng = np.random.default_rng(0)
    k, rk = rng.binomial(n, rate, 20000), rng.binomial(rn, rate, 20000)
    # each distinct (k, rk) pair of the 20,000 draws decided once, counted as often as drawn
    pairs, times = np.unique(np.stack([k, rk], 1), axis=0, return_counts=True)
    sampled = sum(int(c) for (a, b), c in zip(pairs, times) if inside_both_intervals(a, n, b, rn)) / len(k)
    assert abs(perfect_sim_pass_probability(rate, n, rn) - sampled) < 0.015
    assert perfect_sim_pass_probability(0.0, n, rn) == pytest.approx(1.0)  # 0 of n and 0 of rn always agree


def test_a_small_experiment_screens_terrains_and_reads_a_calibration(tmp_path):
    import json

    from cloning.app.simreal import SimRealConfig, run_simreal_experiment
    from emu_mjx import RobotParams

    cal = tmp_path / "sysid.json"
    cal.write_text(json.dumps({"calibrated_robot": {**RobotParams().to_dict(), "motor_torque": 9.0}}))
    cfg = SimRealConfig(sim_episodes=2, real_episodes=1, step_budget=6, screen_terrains=5, screen_episodes=1,
                        calibration=str(cal))
    summary = run_simreal_experiment(cfg, str(tmp_path / "out"), progress=False)
    assert summary["calibrated_robot"]["motor_torque"] == 9.0 and summary["fits"] == []
    assert len(summary["screening"]["chosen"]) == 4 == len(set(summary["screening"]["chosen"]))
    assert len(summary["rows"]) == 2 * 4 * 3  # Always Forward and Default MDP, 4 terrains, 3 worlds
    md = (tmp_path / "out" / "simreal.md").read_text()
    assert "Terrains chosen as the paper chose them: 5 candidate sequences" in md and "identical to reality" in md
    bad = tmp_path / "bad.json"
    bad.write_text("[]")
    with pytest.raises(ValueError, match="no 'calibrated_robot'"):
        run_simreal_experiment(SimRealConfig(calibration=str(bad)), str(tmp_path / "out2"), progress=False)


def test_identifiability_lines_name_each_direction_and_its_verdict():
    from cloning.app.simreal import identifiability_lines

    ident = {"params": ["motor_torque", "chassis_mass"], "relative_se": [0.005, 0.0049],
             "directions": [{"name": "motor_torque * chassis_mass^0.98", "se": 0.007, "fits_spread": 0.13,
                             "identified": False},
                            {"name": "chassis_mass / motor_torque^0.98", "se": 0.001, "fits_spread": 0.004,
                             "identified": True}]}
    lines = identifiability_lines(ident, 0.05)
    assert lines[0] == "relative standard error (Fisher, from the noise): motor_torque 0.50 %, chassis_mass 0.49 %"
    assert lines[1] == ("  motor_torque * chassis_mass^0.98: Fisher 0.70 %; the fits 13.0 % apart: "
                        "NOT identified (fits more than 5 % apart)")
    assert lines[2] == "  chassis_mass / motor_torque^0.98: Fisher 0.10 %; the fits 0.4 % apart: identified"
    one_fit = {**ident, "directions": [{"name": "wheel_radius", "se": 0.001}]}
    assert identifiability_lines(one_fit, 0.05)[1] == "  wheel_radius: Fisher 0.10 %"


def test_a_calibration_fitted_at_another_step_is_noted():
    from cloning.app.simreal import timestep_note

    assert timestep_note({"calibrated_robot": {}}, 0.01) is None  # a simreal.json or an older sysid.json
    assert timestep_note({"physics": {"timestep": 0.01}}, 0.01) is None
    assert "fitted with a 0.005 s step and the episodes run at 0.01 s" in timestep_note({"physics": {"timestep": 0.005}},
                                                                                         0.01)
