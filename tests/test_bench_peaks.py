"""The bench's roofline fractions divide by the peaks of the card it ran on."""

from experiments.bench import card_peaks, roofline_row


def test_peaks_follow_the_device_kind():
    assert card_peaks("NVIDIA H200")["bytes_per_s"] == 4.8e12
    assert card_peaks("NVIDIA H100 80GB HBM3")["bytes_per_s"] == 3.35e12
    other = card_peaks("cpu")
    assert other["card"] == "H100" and other["assumed"]
    assert not card_peaks("NVIDIA H200")["assumed"]


def test_roofline_row_by_hand():
    # 2.4e9 bytes and 1.2e10 FLOPs over 1,000 agent steps: 2.4 MB and 12 MFLOP a step.
    # At 5e5 steps/s on an H200: 2.4e6 * 5e5 = 1.2e12 B/s of 4.8e12 = 0.25 of its
    # bandwidth, 1.2e7 * 5e5 = 6e12 FLOP/s of 989e12 = 0.006067 of its bf16 rate.
    row = roofline_row({"flops": 1.2e10, "bytes": 2.4e9}, 1000, 5e5, card_peaks("NVIDIA H200"))
    assert row["bytes_per_step"] == 2.4e6 and row["flops_per_step"] == 1.2e7
    assert abs(row["frac_bandwidth"] - 0.25) < 1e-12
    assert abs(row["frac_bf16"] - 6e12 / 989e12) < 1e-12
    # The same figures against the H100's 3.35 TB/s: 1.2e12 / 3.35e12 = 0.3582.
    h100 = roofline_row({"flops": 1.2e10, "bytes": 2.4e9}, 1000, 5e5,
                        card_peaks("NVIDIA H100 80GB HBM3"))
    assert abs(h100["frac_bandwidth"] - 1.2 / 3.35) < 1e-12
    # Without a measured rate only the counts are reported.
    assert set(roofline_row({"flops": 1.0, "bytes": 1.0}, 1, None)) == {"flops_per_step",
                                                                        "bytes_per_step"}
