"""Evaluation: predict and score BOP test splits, and calibrate a model's confidence thresholds.

    evaluate             `pvit6d evaluate`: every target of a split predicted and scored
    scoring              `pvit6d eval-results`: BOP-style scoring of a results CSV (ADD(-S) recall, AUC)
    confidence_analysis  confidence against 3D IoU (Spearman rho, plots)
    error_breakdown      the pose error split into lateral, depth and rotation parts
    calibrate            `pvit6d calibrate`: per-object thresholds that keep a promised precision

The pose metrics themselves (ADD, ADD-S, MSSD, MSPD) are `pvit6d.metrics`, shared with training.
"""
