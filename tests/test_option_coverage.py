"""Every option a user can pass — each `hodata convert` and `hodata stats` flag (preset parameters included), each
loader option, each training-config key and each model option — names the tests that show it
changes what it says it changes. A new option without one fails here, and so does a named test
that no longer exists or no longer mentions the option: an option silently ignored is the
commonest survivor of a mutation run, and this keeps each one covered by a test that can see it."""

import argparse
import ast
import dataclasses
import re
from pathlib import Path

import pytest

TESTS = Path(__file__).resolve().parent

# option -> the tests (file::function, or a fixture they use) that show its effect; at least one of
# them names the option
COVERAGE = {
    ("convert", "--dataset"): ["test_cli_basics.py::test_stats_writes_into_the_output_by_default"],
    ("convert", "--root"): ["test_bad_input.py::test_a_root_one_level_too_high_or_too_low_names_the_folder_that_looks_right"],
    ("convert", "--split"): ["test_dexycb_splits.py::test_dry_run_reads_no_images"],
    ("convert", "--out"): ["test_bad_input.py::test_unwritable_out_is_a_one_line_error"],
    ("convert", "--staging"): ["test_s3.py::test_kill_and_resume_and_partitions_on_two_machines"],
    ("convert", "--name"): ["test_hostile_files.py::test_plain_names_are_accepted_and_the_shards_carry_them",
                            "test_hostile_files.py::test_convert_refuses_a_name_that_is_not_one_plain_component"],
    ("convert", "--shard-size"): ["test_dexycb_convert.py::s0_val", "test_dexycb_convert.py::test_manifest_and_shardindex"],
    ("convert", "--workers"): ["test_oakink.py::test_the_same_bytes_for_any_worker_count_and_strict_stops_at_a_bad_sample"],
    ("convert", "--partition"): ["test_writer.py::test_partitions_share_one_output"],
    ("convert", "--resume"): ["test_obman.py::test_a_rerun_says_it_resumed_the_earlier_plan_and_overwrite_replans"],
    ("convert", "--overwrite"): ["test_writer.py::test_overwrite_deletes_only_what_hodata_wrote",
                                 "test_obman.py::test_a_rerun_says_it_resumed_the_earlier_plan_and_overwrite_replans"],
    ("convert", "--no-resume"): ["test_obman.py::test_a_rerun_says_it_resumed_the_earlier_plan_and_overwrite_replans"],
    ("convert", "--dry-run"): ["test_dexycb_splits.py::test_dry_run_reads_no_images", "test_fhb.py::test_dry_run_needs_no_videos"],
    ("convert", "--strict"): ["test_bad_input.py::test_strict_stops_at_the_first_bad_sample",
                              "test_bad_input.py::test_strict_also_stops_at_plan_rejects"],
    ("convert", "--allow-empty"): ["test_bad_input.py::test_a_preset_that_selects_nothing_is_one_line_unless_allowed"],
    ("convert", "--with"): ["test_dexycb_convert.py::s0_val", "test_dexycb_convert.py::test_every_sample_matches_its_source"],
    ("convert", "--image-format"): ["test_ho3d.py::test_transcoding_to_jpeg_is_opt_in"],
    ("convert", "--jpeg-quality"): ["test_ho3d.py::test_transcoding_to_jpeg_is_opt_in"],
    ("convert", "--max-side"): ["test_fhb.py::test_max_side_downscales_with_k"],
    ("convert", "--no-progress"): ["test_cli_basics.py::test_stats_writes_into_the_output_by_default"],
    ("convert", "--mano-dir"): ["test_mano.py::test_converters_store_hand_vertices"],
    ("convert", "--contact-mm"): ["test_fhb.py::test_fhb_minus_honours_contact_mm",
                                  "test_dexycb_minus.py::test_minus_train_keeps_exactly_the_close_frames"],
    ("convert", "--contact-points"): ["test_mano.py::test_dexycb_minus_with_vertex_contact"],
    ("convert", "--ycb-models"): ["test_ho3d.py::test_ycb_models_elsewhere_are_found_with_the_option"],
    ("convert", "--version"): ["test_ho3d_v3.py::test_versions_are_checked_and_never_mixed"],
    ("convert", "--shapenet-root"): ["test_obman.py::test_bad_roots_exit_2"],
    ("convert", "--categories"): ["test_obman.py::test_category_filter"],
    ("loader", "sampling"): ["test_epochs.py::test_replacement_sampling_stays_available"],
    ("loader", "weights"): ["test_stream.py::test_mixing_weights", "test_epochs.py::test_mixing_rules_give_the_counts_worked_out_by_hand"],
    ("loader", "repeat"): ["test_epochs.py::test_an_output_repeated_three_times_comes_three_times_a_pass"],
    ("loader", "choose"): ["test_epochs.py::test_mixing_rules_give_the_counts_worked_out_by_hand"],
    ("loader", "batch_size"): ["test_stream.py::test_batches_keep_the_documented_contract"],
    ("loader", "num_workers"): ["test_epochs.py::test_every_sample_once_per_pass_for_any_ranks_and_workers"],
    ("loader", "crop_size"): ["test_stream.py::test_reduced_jpeg_decoding_keeps_the_crop_exact"],
    ("loader", "crop_scale"): ["test_loader_options.py::test_crop_scale_sets_the_side_from_the_longer_box_side"],
    ("loader", "augment"): ["test_epochs.py::test_augmentation_draws_do_not_depend_on_the_layout"],
    ("loader", "center_jitter"): ["test_stream.py::test_region_decoding_gives_the_full_decodes_crop"],
    ("loader", "scale_sigma"): ["test_loader_options.py::test_scale_sigma_and_scale_clip_set_the_augmentation_scale"],
    ("loader", "scale_clip"): ["test_loader_options.py::test_scale_sigma_and_scale_clip_set_the_augmentation_scale"],
    ("loader", "rotation"): ["test_stream.py::test_region_decoding_gives_the_full_decodes_crop"],
    ("loader", "color_jitter"): ["test_loader_options.py::test_color_jitter_changes_the_colours_and_nothing_else"],
    ("loader", "flip_left"): ["test_stream.py::test_left_hands_are_mirrored_consistently"],
    ("loader", "object_points"): ["test_stream.py::test_batches_keep_the_documented_contract"],
    ("loader", "shuffle_buffer"): ["test_epochs.py::test_replacement_sampling_stays_available"],
    ("loader", "shuffle_block"): ["test_epochs.py::test_an_output_repeated_three_times_comes_three_times_a_pass"],
    ("loader", "seed"): ["test_epochs.py::test_a_pass_is_a_permutation_that_changes_with_the_pass_and_the_seed"],
    ("loader", "epoch_batches"): ["test_epochs.py::test_replacement_sampling_stays_available"],
    ("loader", "start_step"): ["test_stream.py::test_training_stream_resumes_exactly_and_ranks_get_equal_batches"],
    ("loader", "resume_state"): ["test_epochs.py::test_resume_at_another_world_size_and_worker_count_completes_the_pass"],
    ("loader", "rank"): ["test_epochs.py::test_every_sample_once_per_pass_for_any_ranks_and_workers"],
    ("loader", "world_size"): ["test_epochs.py::test_every_sample_once_per_pass_for_any_ranks_and_workers"],
    ("loader", "pin_memory"): ["test_stream.py::test_own_storage_copies_shared_views_and_keeps_pinned_tensors"],
    ("loader", "reduced_decode"): ["test_stream.py::test_reduced_jpeg_decoding_keeps_the_crop_exact"],
    ("loader", "region_decode"): ["test_stream.py::test_region_decoding_gives_the_full_decodes_crop"],
    ("loader", "device_decode"): ["test_stream.py::test_device_decoding_through_the_loader"],
    ("loader", "cache_dir"): ["test_remote.py::test_the_loader_passes_its_cache_folder_and_limit_to_the_cache"],
    ("loader", "cache_bytes"): ["test_remote.py::test_the_loader_passes_its_cache_folder_and_limit_to_the_cache"],
    ("train", "name"): ["test_train_options.py::test_warmup_log_every_max_steps_and_stage_rates"],
    ("train", "out"): ["test_model_exchange.py::test_training_config_without_out_or_train_is_one_line"],
    ("train", "seed"): ["test_train_options.py::test_seed_and_init_from"],
    ("train", "device"): ["test_train_options.py::test_a_device_that_torch_does_not_know_is_one_line"],
    ("train", "mano_dir"): ["test_model_exchange.py::test_evaluate_usage_errors_are_one_line"],
    ("train", "train"): ["test_model_exchange.py::test_training_config_without_out_or_train_is_one_line"],
    ("train", "weights"): ["test_train_options.py::test_loader_keys_and_mixing_weights_reach_the_loader"],
    ("train", "eval"): ["test_train_options.py::test_eval_every_eval_batches_and_eval_contact"],
    ("train", "model"): ["test_learnability.py::test_a_short_training_beats_the_mean_predictor_on_held_out_data"],
    ("train", "loader"): ["test_model.py::test_checkpoint_resumes_to_the_identical_next_loss"],
    ("train", "stages"): ["test_train_options.py::test_warmup_log_every_max_steps_and_stage_rates"],
    ("train", "epochs"): ["test_train_options.py::test_warmup_log_every_max_steps_and_stage_rates"],
    ("train", "lr"): ["test_train_options.py::test_warmup_log_every_max_steps_and_stage_rates"],
    ("train", "freeze_encoders"): ["test_model_exchange.py::test_frozen_stage_keeps_encoder_batchnorm_statistics"],
    ("train", "init_from"): ["test_train_options.py::test_seed_and_init_from"],
    ("train", "backbone_weights"): ["test_train_options.py::test_backbone_weights_load_into_both_encoders_and_another_file_needs_allowing"],
    ("train", "allow_other_backbone_weights"): [
        "test_train_options.py::test_backbone_weights_load_into_both_encoders_and_another_file_needs_allowing"],
    ("train", "require_backbone_weights"): ["test_model_exchange.py::test_real_data_config_needs_imagenet_weights"],
    ("train", "freeze_batchnorm"): ["test_train_options.py::test_freeze_batchnorm_keeps_every_running_statistic"],
    ("train", "grad_clip"): ["test_train_options.py::test_grad_clip_bounds_the_step"],
    ("train", "warmup_steps"): ["test_train_options.py::test_warmup_log_every_max_steps_and_stage_rates"],
    ("train", "amp"): ["test_train_options.py::test_amp_and_channels_last_are_applied"],
    ("train", "channels_last"): ["test_train_options.py::test_amp_and_channels_last_are_applied"],
    ("train", "log_every"): ["test_train_options.py::test_warmup_log_every_max_steps_and_stage_rates"],
    ("train", "eval_every"): ["test_train_options.py::test_eval_every_eval_batches_and_eval_contact"],
    ("train", "eval_batches"): ["test_train_options.py::test_eval_every_eval_batches_and_eval_contact"],
    ("train", "eval_contact"): ["test_train_options.py::test_eval_every_eval_batches_and_eval_contact"],
    ("train", "checkpoint_every"): ["test_model.py::test_checkpoint_resumes_to_the_identical_next_loss"],
    ("train", "max_steps"): ["test_train_options.py::test_warmup_log_every_max_steps_and_stage_rates"],
    ("train", "bn_recalibration_batches"): ["test_train_options.py::test_bn_recalibration_batches_replaces_the_running_statistics",
                                         "test_model_exchange.py::test_batchnorm_recalibration_is_the_exact_average_over_its_batches"],
    ("model", "image_size"): ["test_train_options.py::test_loader_keys_and_mixing_weights_reach_the_loader"],
    ("model", "iterations"): ["test_model_exchange.py::test_more_iterations_change_the_output"],
    ("model", "use_agcn"): ["test_model.py::test_forward_shapes_and_overfitting"],
    ("model", "exchange"): ["test_model_exchange.py::test_ablation_layers_run_and_learn"],
    ("model", "heads"): ["test_model.py::test_graph_convolution_neighbourhood_and_history"],
    ("model", "node_features"): ["test_model_options.py::test_sizes_follow_feature_hidden_message_width_and_spiral_length"],
    ("model", "neighbourhood"): ["test_model.py::test_graph_convolution_neighbourhood_and_history"],
    ("model", "threshold"): ["test_model_exchange.py::test_fast_attention_equals_the_dense_neighbourhood"],
    ("model", "aggregate"): ["test_model.py::test_graph_convolution_neighbourhood_and_history"],
    ("model", "spiral_length"): ["test_model_options.py::test_sizes_follow_feature_hidden_message_width_and_spiral_length"],
    ("model", "bounded_messages"): ["test_model_options.py::test_bounded_messages_normalise_the_message_and_only_that"],
    ("model", "exchange_gate_init"): ["test_model_options.py::test_bounded_messages_normalise_the_message_and_only_that",
                                      "test_model_options.py::test_gate_inits_start_each_branch_gate_and_a_zero_gate_passes_no_message"],
    ("model", "hand_message_gate_init"): [
        "test_model_options.py::test_gate_inits_start_each_branch_gate_and_a_zero_gate_passes_no_message"],
    ("model", "message_width"): ["test_model_options.py::test_sizes_follow_feature_hidden_message_width_and_spiral_length"],
    ("model", "message_into"): ["test_model_options.py::test_message_into_encoder_adds_every_message_to_the_encoder_feature"],
    ("model", "detach_meshes"): ["test_model_options.py::test_detach_meshes_decides_whether_a_branch_loss_reaches_the_other_branch"],
    ("model", "iteration_loss_weight"): ["test_model_options.py::test_iteration_loss_weight_supervises_the_estimates_before_the_final_ones"],
    ("model", "feature_size"): ["test_model_options.py::test_atlas_points_picks_the_icosphere_and_feature_size_is_refused_unless_512"],
    ("model", "mano_hidden"): ["test_model_options.py::test_sizes_follow_feature_hidden_message_width_and_spiral_length"],
    ("model", "global_rotation"): ["test_model_options.py::test_global_rotation_6d_is_the_same_hand_as_that_axis_angle"],
    ("model", "atlas_points"): ["test_model_options.py::test_atlas_points_picks_the_icosphere_and_feature_size_is_refused_unless_512"],
    ("model", "atlas_scale"): ["test_model_options.py::test_atlas_scale_scales_the_decoded_shape_about_the_translation"],
    ("model", "object_classes"): ["test_model_options.py::test_object_classes_and_asso_scaled_reach_the_loss"],
    ("model", "asso_temperature"): ["test_model_options.py::test_object_classes_and_asso_scaled_reach_the_loss"],
    ("model", "asso_scaled"): ["test_model_options.py::test_object_classes_and_asso_scaled_reach_the_loss"],
    ("model", "asso_balance"): ["test_model_options.py::test_asso_balance_and_share_set_the_gradient_share"],
    ("model", "asso_share"): ["test_model_options.py::test_asso_balance_and_share_set_the_gradient_share",
                             "test_model_options.py::test_a_step_on_the_shipped_loss_lowers_the_associative_term"],
    ("model", "loss_weights"): ["test_model_options.py::test_asso_balance_and_share_set_the_gradient_share"],
    ("stats", "--out"): ["test_cli_basics.py::test_stats_writes_into_the_output_by_default"],
    ("stats", "--samples"): ["test_report.py::test_stats_numbers_equal_independent_counts",
                             "test_report.py::test_the_report_page_reads_as_a_researcher_reads_it"],
    ("stats", "--browse"): ["test_report.py::test_the_report_page_reads_as_a_researcher_reads_it",
                            "test_browse.py::test_the_stats_report_opens_with_every_figure_and_its_links_filter_the_table"],
    ("model", "mano_tips"): ["test_model_options.py::test_mano_tips_picks_the_fingertip_vertices"],
}


def _options():
    from hodata.cli import build_parser
    from hodata.stream import LoaderConfig

    subs = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction)).choices
    found = [("convert", o) for a in subs["convert"]._actions for o in a.option_strings
             if o.startswith("--") and o != "--help"]
    found += [("stats", o) for a in subs["stats"]._actions for o in a.option_strings
              if o.startswith("--") and o != "--help"]
    found += [("loader", f.name) for f in dataclasses.fields(LoaderConfig) if f.name not in ("dirs", "mode")]
    try:
        from hodata.model.config import ModelConfig
        from hodata.model.train import STAGE_KEYS, TOP_KEYS
    except ImportError:  # without torch: the model's options are not there to cover
        return found
    found += [("train", k) for k in sorted(TOP_KEYS | STAGE_KEYS)]
    found += [("model", f.name) for f in dataclasses.fields(ModelConfig)]
    return found


def _functions():
    out = {}
    for f in TESTS.glob("test_*.py"):
        src = f.read_text()
        lines = src.splitlines()
        for node in ast.parse(src).body:
            if isinstance(node, ast.FunctionDef):  # with its decorators (parametrize tables)
                first = min([node.lineno] + [d.lineno for d in node.decorator_list])
                out[f"{f.name}::{node.name}"] = "\n".join(lines[first - 1:node.end_lineno])
    return out


def test_every_option_names_tests_that_exist_and_use_it():
    options, functions, problems = _options(), _functions(), []
    missing = [o for o in options if o not in COVERAGE]
    assert not missing, f"options without a test that shows their effect (add them to COVERAGE): {missing}"
    for (kind, name), tests in COVERAGE.items():
        if (kind, name) not in options and kind in {k for k, _ in options}:
            pytest.fail(f"{kind} {name}: no longer an option; drop it from COVERAGE")
        assert tests, (kind, name)
        # a key also counts after a written "\\n" (a YAML text in a Python string)
        word = re.compile(re.escape(name) if name.startswith("--") else r"(?:\b|(?<=\\n))" + re.escape(name) + r"\b")
        gone = [t for t in tests if t not in functions]
        problems += [f"{kind} {name}: {t} does not exist" for t in gone]
        if not gone and not any(word.search(functions[t]) for t in tests):
            problems.append(f"{kind} {name}: none of {tests} mentions it")
    assert not problems, "\n".join(problems)
