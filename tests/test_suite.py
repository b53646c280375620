"""suite.toml: the keys every loader must understand, typed loading, one-line errors, exact round trip."""

from __future__ import annotations

import math

import pytest

from vanav.errors import DataWarning

from vanav.errors import InputError
from vanav.suite import Suite, default_suite, imu_noise_from_datasheet, load_suite, save_suite

INTERFACES_EXAMPLE = """
[site]
latitude_deg = 63.4396

[imu]
rotation_rpy_deg = [0, 0, 0]
accel_noise_density = 0.0
gyro_noise_density = 0.0
accel_random_walk = 0.0
gyro_random_walk = 0.0
t_acc_s = 1000.0
t_gyro_s = 1000.0

[dvl]
lever_arm_m = [0, 0, 0]
sigma_m_s = 0.01

[camera]
t_b_cam_m = [0, 0, 0]

[tags]
psi_off_deg = 0.0
d_thres_m = 20.0
min_tags = 2
sigma_pos_m = 0.1
sigma_yaw_deg = 1.0

[position]
sigma_m = 1.0

[initial_state]
t_s = 0.0
p_n_m = [0, 0, 0]
v_n_m_s = [0, 0, 0]
rpy_deg = [0, 0, 0]
b_acc = [0, 0, 0]
b_gyro = [0, 0, 0]
sigma_p_m = 0.1
sigma_v_m_s = 0.1
sigma_rpy_deg = [1, 1, 3]
sigma_b_acc = 0.01
sigma_b_gyro = 0.001
"""


def _write(tmp_path, text):
    p = tmp_path / "suite.toml"
    p.write_text(text)
    return p


def test_interfaces_example_loads_with_every_key(tmp_path):
    s = load_suite(_write(tmp_path, INTERFACES_EXAMPLE))
    assert s.site.latitude_deg == 63.4396
    assert s.imu.t_acc_s == 1000.0 and s.imu.rotation_rpy_deg == (0.0, 0.0, 0.0)
    assert s.dvl.sigma_m_s == 0.01
    assert s.tags.min_tags == 2 and s.tags.d_thres_m == 20.0
    assert s.initial_state.sigma_rpy_deg == (1.0, 1.0, 3.0)
    assert s.initial_state.sigmas()[9:12] == pytest.approx([math.radians(1), math.radians(1), math.radians(3)])


def test_round_trip_is_exact(tmp_path):
    s = default_suite()
    save_suite(s, tmp_path / "a.toml")
    assert load_suite(tmp_path / "a.toml").to_dict() == s.to_dict()


def test_unknown_keys_and_sections_are_kept(tmp_path):
    with pytest.warns(DataWarning, match=r"\[imu\] vendor: unknown key, kept but not used"):
        s = load_suite(_write(tmp_path, "[imu]\nvendor = 'ADI'\n[logbook]\nskipper = 'Ola'\n"))
    assert s.imu.extra == {"vendor": "ADI"} and s.extra == {"logbook": {"skipper": "Ola"}}
    save_suite(s, tmp_path / "b.toml")
    with pytest.warns(DataWarning, match="vendor"):
        assert load_suite(tmp_path / "b.toml").to_dict() == s.to_dict()


def test_tag_layout_is_the_id_lookup_table(tmp_path):
    s = load_suite(_write(tmp_path, '[tags]\n[tags.layout]\n"3" = [0, 0, 0]\n"7" = [1.05, 0, 0]\n'))
    assert s.tags.layout == {3: (0.0, 0.0, 0.0), 7: (1.05, 0.0, 0.0)}


@pytest.mark.parametrize(
    "text, expected",
    [
        ("[imu]\naccel_noise_density = 'abc'\n", "[imu] accel_noise_density: expected a number"),
        ("[imu]\nt_acc_s = -5.0\n", "[imu] t_acc_s: -5.0 must be > 0"),
        ("[imu]\nrotation_rpy_deg = [0, 0]\n", "[imu] rotation_rpy_deg: expected a list of 3 numbers"),
        ("[site]\nlatitude_rad = 1.107\n", "[site] latitude_rad: wrong unit; vanav reads this quantity as latitude_deg"),
        ("[site]\nlatitude_deg = 100.0\n", "latitude_deg: 100.0 is not a latitude in degrees"),
        ("[tags]\nmin_tags = 2.5\n", "[tags] min_tags: expected an integer"),
        ("[tags]\nsigma_yaw_rad = 0.01\n", "sigma_yaw_rad: wrong unit; vanav reads this quantity as sigma_yaw_deg"),
        ("[dvl]\nlever_arm_m = 'bow'\n", "[dvl] lever_arm_m: expected a list of 3 numbers"),
        ("[tags.layout]\nx = [0, 0, 0]\n", "tag id 'x' is not an integer"),
        ("[imu\n", "not valid TOML"),
    ],
)
def test_bad_suite_gives_one_line_naming_the_key(tmp_path, text, expected):
    with pytest.raises(InputError) as err:
        load_suite(_write(tmp_path, text))
    msg = str(err.value)
    assert expected in msg and "\n" not in msg and "suite.toml" in msg


def test_missing_suite_file_is_named(tmp_path):
    with pytest.raises(InputError, match="no such suite file"):
        load_suite(tmp_path / "nope.toml")


def test_datasheet_helper_gives_the_authors_adis16490_densities():
    d = imu_noise_from_datasheet(0.09, 0.008, 1.8, 3.6, correlation_time_s=1000.0)
    # The white-noise figures of the authors' Qd (the recorded system): 2.618e-5 and 1.333e-4.
    assert d["gyro_noise_density"] == pytest.approx(2.618e-5, rel=1e-3)
    assert d["accel_noise_density"] == pytest.approx(1.333e-4, rel=1e-3)
    # Gauss-Markov driving densities sigma_b sqrt(2/T).
    assert d["gyro_random_walk"] == pytest.approx(math.radians(1.8) / 3600 * math.sqrt(2e-3), rel=1e-12)
    assert d["accel_random_walk"] == pytest.approx(3.6e-6 * 9.80665 * math.sqrt(2e-3), rel=1e-12)


def test_datasheet_helper_rejects_negative_figures():
    with pytest.raises(InputError, match="arw_deg_sqrt_h"):
        imu_noise_from_datasheet(-0.1, 0.008, 1.8, 3.6)


def test_empty_suite_has_paper_defaults():
    s = Suite()
    assert s.imu.t_acc_s == 1000.0 and s.dvl is None and s.site.latitude_deg == 63.4396
