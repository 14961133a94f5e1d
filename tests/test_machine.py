from appliance.lab.machine import cpu_model, machine


def test_cpu_model_is_read_from_cpuinfo(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text("processor\t: 0\nvendor_id\t: GenuineIntel\nmodel name\t: Intel(R) Xeon(R) CPU @ 2.00GHz\n")
    assert cpu_model(info) == "Intel(R) Xeon(R) CPU @ 2.00GHz"
    assert cpu_model(tmp_path / "absent") == "unknown CPU"
    assert machine().endswith(" cores") and machine().split(", ")[-1].split()[0].isdigit()
