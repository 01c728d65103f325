"""The paper's reported numbers (SPEC.md section 4): the *reference column* beside ours, never a result."""

CLAIMS = {
    "F1_equal_vs_individual_median_reduction_pct": 18.1,
    "F1_different_vs_individual_median_reduction_pct": 56.2,
    "F2_different_beats_equal_share_pct": 60.0,
    "F2_equal_beats_average_share_pct": 100.0,      # "both beat the average model in every run"
    "F2_different_beats_average_share_pct": 100.0,
    "F3_ensembles_lower_median": True,              # "ensembles: lower variance and smaller median steady-state error"
    "F3_ensembles_lower_spread": True,
    "F4_position_mse_reduction_equal_pct": 3.8,
    "F4_position_mse_reduction_different_pct": 1.7,
    "F4_velocity_mse_reduction_equal_pct": 24.1,
    "F4_velocity_mse_reduction_different_pct": 10.4,
    "F4_single_case_ensembles_below_singles": True,  # "single case: ensembles 1.125 vs singles 1.128 to 1.260"
}
