"""The paper's reported numbers (SPEC.md section 4): the *reference column* beside ours, never a result."""

CLAIMS = {
    "F1_equal_vs_individual_median_reduction_pct": 18.1,
    "F1_different_vs_individual_median_reduction_pct": 56.2,
    "F2_different_beats_equal_share_pct": 60.0,
    "F4_position_mse_reduction_equal_pct": 3.8,
    "F4_position_mse_reduction_different_pct": 1.7,
    "F4_velocity_mse_reduction_equal_pct": 24.1,
    "F4_velocity_mse_reduction_different_pct": 10.4,
}
