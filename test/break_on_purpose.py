"""Break the code on purpose, one way at a time, and check that the test guarding that promise fails.

Each entry is (what breaks, file, exact text, its broken replacement, the test that must fail). The
file is restored after its test (also on Ctrl-C), and the script refuses to start on a checkout with
uncommitted changes so that restoring can never lose work. Not collected by pytest (slow: minutes per
entry); run it by hand when a test is rewritten:

    .venv/bin/python test/break_on_purpose.py              # every entry
    .venv/bin/python test/break_on_purpose.py speed2 QoS   # entries whose description has one of these
    .venv/bin/python test/break_on_purpose.py --list
"""
from __future__ import annotations

import argparse
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

BREAKS = [
    ("a live-loop bag keeps step records whose next observation is missing", "nac_ros/bags/reader.py",
     '        elif not ctx.has_observation(int(r["next_obs_stamp_ns"]), after_step=True):', "        elif False:",
     "test/test_live_recording.py"),
    ("the quick preset fine-tunes 2000 steps, not the README's 20 000", "nac_ros/learning/config.py",
     "QUICK_ONLINE_STEPS = 20_000", "QUICK_ONLINE_STEPS = 2_000",
     "test/test_readme_options.py::test_make_demo_command_trains_on_the_bundled_bag"),
    ("a node's spin waits unbounded for a signal's wake-up", "nac_ros/nodes/common.py",
     "    node.create_timer(SPIN_WAKE_S, lambda: None, clock=Clock(clock_type=ClockType.STEADY_TIME))\n", "",
     "test/test_ctrl_c.py::test_a_noted_signal_ends_the_spin_even_when_the_executor_missed_its_wake_up"),
    ("the cockpit takes a record of the old episode that arrives while its reset is under way",
     "nac_ros/nodes/cockpit_node.py",
     "        self.new_episode(None if self.episode_seen is None else self.episode_seen + 1)",
     "        self.new_episode()", "test/test_cockpit.py::test_driver_commands_follow_the_sims_set_point"),
    ("nac-loop drive --record drives before its recorder is connected to the sim", "nac_ros/cli/loop.py",
     '            if spec.name == "sim_node" and args.mode == "drive" and args.record is not None:',
     "            if False:", "test/test_loop.py::test_drive_runs_the_policy_and_ctrl_c_leaves_a_closed_bag"),
    ("sim_node's service queue is the DDS default of 10", "nac_ros/nodes/sim_node.py",
     "SERVICE_QUEUE = 256", "SERVICE_QUEUE = 10",
     "test/test_sim_node_hardening.py::test_100_concurrent_resets_are_all_answered"),
    ("the recorder makes no graph scans for topics that appear later", "nac_ros/nodes/recorder_node.py",
     "        if self._closed:\n            return\n        graph = None", "        return\n        graph = None",
     "test/test_recorder_node.py::test_a_foreign_topic_that_appears_later_is_recorded_with_its_publishers_qos"),
    ("the camera QoS is reliable instead of best effort", "nac_ros/bags/topics.py",
     'IMAGE = TopicSpec("camera/image_raw", "sensor_msgs/msg/Image", "sensor_data", 5)',
     'IMAGE = TopicSpec("camera/image_raw", "sensor_msgs/msg/Image", "reliable", 5)',
     "test/test_readme_sim.py::test_each_topic_offers_the_qos_of_the_readme_table"),
    ("sim_node publishes reward before /clock", "nac_ros/nodes/sim_node.py",
     "        self._publish_clock(next_stamp)\n        self.pub_reward.publish(Float32(data=float(reward)))",
     "        self.pub_reward.publish(Float32(data=float(reward)))\n        self._publish_clock(next_stamp)",
     "test/test_readme_sim.py::test_every_step_publishes_clock_reward_record_then_image_and_odom"),
    ("sim_node reward:=speed2 gives the lane reward", "nac_ros/nodes/sim_node.py",
     'reward=p["reward"],', 'reward="lane",', "test/test_readme_sim.py::test_reward_speed2_is_the_speed_squared_reward"),
    ("policy_node sample:=true acts greedily", "nac_ros/nodes/policy_node.py",
     "action = self.policy.act(obs, sample=self.sample)", "action = self.policy.act(obs, sample=False)",
     "test/test_readme_options.py::test_policy_node_sample_true_samples_pi_q"),
    ("policy_node sends every 7th action index twice", "nac_ros/nodes/policy_node.py",
     "            self.pub_action.publish(UInt8(data=action))  # the index first",
     "            self.pub_action.publish(UInt8(data=action)) if stamp % 7 else None\n"
     "            self.pub_action.publish(UInt8(data=action))  # the index first",
     "test/test_policy_node.py::test_policy_drives_lockstep_sim_and_its_actions_replay_exactly"),
    ("teleop's space keeps the speed instead of braking", "nac_ros/nodes/teleop_node.py",
     "                self.throttle, self.throttle_until, self.throttle_ticks = 2, now + self.key_timeout, 1",
     "                self.throttle, self.throttle_until, self.throttle_ticks = 1, now + self.key_timeout, 1",
     "test/test_readme_options.py::test_teleop_space_brakes"),
    ("nac-train ignores --topic-*", "nac_ros/cli/train.py",
     '    return BagTopics(**{f: getattr(args, f"topic_{f}") for f in BagTopics.__dataclass_fields__})',
     "    return BagTopics()",
     "test/test_readme_options.py::test_train_topic_options_read_a_bag_recorded_under_other_names"),
    ("--preset paper keeps the quick preset's target period", "nac_ros/learning/config.py",
     '        return paper_config(method) if obs == "pixels" else',
     '        return paper_config(method, target_update_interval=500) if obs == "pixels" else',
     "test/test_readme_options.py::test_preset_paper_and_device_auto_are_parsed_and_configured"),
    ("nac-train --resume of a finished run writes its checkpoint again", "nac_ros/cli/train.py",
     '        print(f"resuming {out} at update {learner.updates}, env step {learner.env_steps}")',
     '        print(f"resuming {out} at update {learner.updates}, env step {learner.env_steps}"); learner.save_checkpoint()',
     "test/test_train_cli.py::test_train_then_policy_node_drives_the_sim"),
    ("nac-train --resume takes another --image-fit", "nac_ros/cli/train.py",
     "    if args.image_fit is not None and args.image_fit != run_fit:", "    if False:",
     "test/test_train_cli.py::test_a_resumed_run_keeps_its_crop_rule"),
    ("nac-gridworld returns 1 after writing everything", "nac_ros/cli/gridworld.py",
     '          f"({time.perf_counter() - t0:.0f} s)")\n    return 0', '          f"({time.perf_counter() - t0:.0f} s)")\n    return 1',
     "test/test_gridworld_experiment.py::test_cli_writes_table_png_and_configs"),
    ("nac-repro --report-only writes the time into summary.json", "nac_ros/experiments/report.py",
     "json.dumps(summary, indent=2, default=float)",
     "json.dumps(dict(summary, written=__import__('time').time()), indent=2, default=float)",
     "test/test_repro.py::test_report_only_redraws_the_same_report_byte_for_byte"),
    ("nac-repro runs finished cells again", "nac_ros/cli/repro.py",
     'json.loads((out / "cell.json").read_text()).get("status") == "done":',
     'json.loads((out / "cell.json").read_text()).get("status") == "never":',
     "test/test_repro.py::test_more_seeds_after_fewer_run_only_the_new_seeds"),
    ("a node's teardown after a signal races rclpy's signal thread", "nac_ros/nodes/common.py",
     "        uninstall_signal_handlers()\n", "",
     "test/test_ctrl_c.py::test_the_teardown_after_a_signal_starts_once_rclpys_signal_thread_is_done"),
    ("a node that crashes in native code prints no Python stack", "nac_ros/nodes/common.py",
     "    faulthandler.enable()", "    pass",
     "test/test_ctrl_c.py::test_a_node_that_crashes_in_native_code_prints_its_python_stack"),
    ("nac-bag reindex repairs a bag that a living process is still recording", "nac_ros/bags/repair.py",
     "    live = recording_in_progress(bag)\n", "    live = None\n",
     "test/test_bag_repair.py::test_a_file_held_open_for_writing_by_another_program_is_refused"),
    ("the bag reader advises nac-bag reindex for a bag that is still being recorded", "nac_ros/bags/reader.py",
     "        if live := recording_in_progress(path):\n", "        if live := None:\n",
     "test/test_bag_repair.py::test_a_live_recording_is_refused_naming_the_recorder_and_left_as_it_is"),
    ("nac-bag reindex stops at the first damaged chunk instead of resyncing on the next one",
     "nac_ros/bags/repair.py", "        found = _next_chunk(data, pos + 1, walk)\n", "        found = None\n",
     "test/test_bag_repair.py::test_a_flipped_byte_in_chunk_2_of_16_drops_only_that_chunk"),
    ("an MCAP chunk names only the channels added while it was open, not those of all its messages",
     "nac_ros/bags/crashsafe.py",
     "        if connection.id not in self.chunk_described:\n            self._describe(connection.id)\n", "",
     "test/test_bag_repair.py::test_a_damaged_chunk_length_drops_only_that_chunk"),
    ("nac-bag reindex replaces the original file without keeping it", "nac_ros/bags/repair.py",
     "    backup = _keep_original(target) if target.exists() else None\n", "    backup = None\n",
     "test/test_bag_repair.py::test_the_repair_keeps_the_original_and_never_overwrites_a_kept_one"),
    ("nac-bag reindex swaps in a repaired copy that it has not read back", "nac_ros/bags/repair.py",
     "            try:\n                _verify(work, work / file.name, topics)\n",
     "            try:\n                pass\n",
     "test/test_bag_repair.py::test_a_copy_that_does_not_read_back_changes_nothing"),
    ("nac-bag reindex rolls a sqlite3 bag's hot journal back into the recording itself", "nac_ros/bags/repair.py",
     "        if journal.exists():  # a hot journal", "        if False:  # a hot journal",
     "test/test_bag_repair.py::test_a_sqlite3_bag_killed_mid_transaction_is_rolled_back_in_a_copy"),
    ("nac-bag reindex ignores a closed bag's summary when a damaged chunk held the only channel records",
     "nac_ros/bags/repair.py", "        _summary_records(data, walk)\n", "",
     "test/test_bag_repair.py::test_channels_lost_with_a_chunk_come_from_the_summary_or_their_messages_are_counted"),
    ("nac-bag reindex starts a copy that the disk has no room for", "nac_ros/bags/repair.py",
     "        _check_room(bag, size)\n", "",
     "test/test_bag_repair.py::test_no_room_for_the_copy_is_refused_in_one_line_changing_nothing"),
    ("nac-bag reindex decompresses a chunk without the bound of its declared size", "nac_ros/bags/repair.py",
     "        raw = decompress_chunk(data[start:start + csize], compression, size)\n",
     "        raw = __import__('backports.zstd').zstd.decompress(data[start:start + csize])\n",
     "test/test_bag_repair.py::test_a_decompression_bomb_is_dropped_in_bounded_memory"),
    ("the MCAP writer reserves no blocks past the file's end for closing it", "nac_ros/bags/crashsafe.py",
     "            if reserve_blocks(fd, offset, size + keep):\n", "            if False:\n",
     "test/test_bag_repair.py::test_a_disk_filled_by_another_process_leaves_a_bag_readable_as_it_is"),
    ("metadata.yaml is written at close into blocks nobody reserved", "nac_ros/bags/crashsafe.py",
     "        self.metapath = _ReservedMetadata(Path(self.metapath))\n", "",
     "test/test_bag_repair.py::test_a_disk_filled_by_another_process_leaves_a_bag_readable_as_it_is[mcap]"),
    ("a sqlite3 bag whose metadata row does not fit on a full disk ends in a traceback", "nac_ros/bags/crashsafe.py",
     "        except sqlite3.Error:  # the metadata row does not fit",
     "        except MemoryError:  # the metadata row does not fit",
     "test/test_bag_repair.py::test_a_disk_filled_by_another_process_leaves_a_bag_readable_as_it_is[sqlite3]"),
    ('the bag reader decompresses a chunk whose index declares 2 GiB from 64 KB', 'nac_ros/bags/reader.py',
     '        problem = limits.chunk_problem(c.compression, c.uncompressed_size, c.compressed_size)\n',
     '        problem = None\n',
     'test/test_hostile_bags.py::test_a_chunk_declaring_2_gib_is_refused_before_decompressing'),
    ("rosbags' chunk decompression is unbounded (a chunk expands past its declared size)", 'nac_ros/bags/reader.py',
     '        table[compression] = lambda data, size, c=compression: limits.decompress_chunk(data, c, size)\n',
     '        pass\n',
     'test/test_hostile_bags.py::test_a_chunk_expanding_past_what_it_declares_stops_at_the_declared_size'),
    ('the bag reader lets time-overlapping chunks declare any bytes in all', 'nac_ros/bags/reader.py',
     '        if open_bytes > limits.MAX_OPEN_CHUNK_BYTES:',
     '        if False:',
     'test/test_hostile_bags.py::test_overlapping_chunks_may_not_declare_more_than_a_reader_holds_at_once'),
    ("the bag reader trusts metadata.yaml's message counts", 'nac_ros/bags/reader.py',
     '    if declared > size // limits.MIN_MESSAGE_BYTES:',
     '    if False:',
     'test/test_hostile_bags.py::test_metadata_claiming_10_to_the_15_images_is_refused'),
    ('the bag reader refuses a bag for one record with linear_x 5000', 'nac_ros/bags/reader.py',
     '        record.update((k, v) for k, v in zip(("linear_x", "angular_z"), twist) if k in record)\n',
     '',
     'test/test_hostile_bags.py::test_a_finite_twist_outside_its_semantics_is_clamped_not_the_bag_refused'),
    ('the bag reader takes a NaN cmd_vel', 'nac_ros/bags/reader.py',
     '        if not math.isfinite(v):\n            raise BagError(f"{path}: {what}: {name} is {v!r}, not a finite number")',
     '        if False:\n            raise BagError(f"{path}: {what}: {name} is {v!r}, not a finite number")',
     'test/test_hostile_bags.py::test_a_non_finite_command_is_still_refused'),
    ('load_checkpoint hands results.json or a folder to torch', 'nac_ros/learning/checkpoint.py',
     '    problem = checkpoint_problem(path)\n    if problem:\n        raise CheckpointError(problem)\n',
     '',
     'test/test_hostile_runs.py::test_load_checkpoint_says_what_the_wrong_file_is_and_what_to_pass'),
    ("load_checkpoint passes on torch's weights_only advice", 'nac_ros/learning/checkpoint.py',
     '    except pickle.UnpicklingError as e:',
     '    except ZeroDivisionError as e:',
     'test/test_hostile_runs.py::test_a_pickled_object_is_refused_without_torchs_unsafe_advice'),
    ('nac-loop drive starts the nodes on a folder or results.json as --checkpoint', 'nac_ros/cli/loop.py',
     '        if args.checkpoint.suffix != ".onnx" and (problem := checkpoint_problem(args.checkpoint)):',
     '        if False:',
     'test/test_hostile_runs.py::test_nac_loop_and_nac_export_refuse_the_wrong_file_in_one_line'),
    ("a checkpoint's replay_file may name ../secret.txt", 'nac_ros/learning/checkpoint.py',
     '    if not isinstance(name, str) or len(name) > 255 or not re.fullmatch(pattern, name):',
     '    if False:',
     'test/test_hostile_runs.py::test_a_checkpoint_naming_a_file_outside_its_run_is_refused'),
    ("a checkpoint's replay file may be a link out of its run", 'nac_ros/learning/checkpoint.py',
     '    if path.is_symlink() or (path.exists() and path.resolve().parent != run.resolve()):',
     '    if False:',
     'test/test_hostile_runs.py::test_a_replay_file_that_is_a_link_out_of_the_run_is_refused'),
    ('a replay of another run with the same slot count resumes', 'nac_ros/learning/learner.py',
     '            if token is not None and replay.pair_token != token:',
     '            if False:',
     'test/test_hostile_runs.py::test_a_replay_of_another_run_with_the_same_slot_count_is_refused'),
    ("a replay file may declare more slots than the machine's memory", 'nac_ros/learning/replay.py',
     '        if declared * slot_bytes > _memory_bytes():',
     '        if False:',
     'test/test_hostile_runs.py::test_a_replay_declaring_10_to_the_12_slots_is_refused_before_allocating'),
    ("a replay file may declare another capacity than its run's config", 'nac_ros/learning/replay.py',
     '        if capacity is not None and declared != capacity:',
     '        if False:',
     'test/test_hostile_runs.py::test_a_replay_declaring_10_to_the_12_slots_is_refused_before_allocating'),
    ("a replay file's members may be deflated (inflated in full by numpy)", 'nac_ros/learning/replay.py',
     '            if info.compress_type != zipfile.ZIP_STORED or info.file_size > size:',
     '            if False:',
     'test/test_hostile_runs.py::test_a_replay_with_a_compressed_member_is_refused_before_inflating_it'),
    ("a replay file's .npy header may declare more than its member holds", 'nac_ros/learning/replay.py',
     '            if declared > info.file_size:',
     '            if False:',
     'test/test_hostile_runs.py::test_a_replay_array_declaring_more_than_it_holds_is_refused'),
    ("an exported model's spec is read unchecked", 'nac_ros/learning/export.py',
     '        spec = _check_spec(doc)\n',
     '        spec = ObservationSpec("state", 1, None, 13)\n',
     'test/test_hostile_runs.py::test_a_spec_with_a_field_missing_or_out_of_range_is_one_line'),
    ("rosbags' per-message decompression is unbounded", 'nac_ros/bags/reader.py',
     '        _rosbag2_reader.zstd = _BoundedZstd(_rosbag2_reader.zstd)\n',
     '        pass\n',
     'test/test_hostile_bags.py::test_a_bag_compressed_per_message_is_decompressed_within_bounds'),
]


def run_one(why: str, path: str, old: str, new: str, test: str) -> bool:
    """Break ``path``, run ``test``, restore; True if the test failed as it must."""
    f = ROOT / path
    text = f.read_text()
    if text.count(old) != 1:
        print(f"## {why}\n  cannot apply: {path} holds the text {text.count(old)} times (the code moved on; update "
              "this entry)", flush=True)
        return False
    try:
        f.write_text(text.replace(old, new))
        r = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", test], cwd=ROOT,
                           capture_output=True, text=True, timeout=1800)
    finally:
        f.write_text(text)
    errors = [line[:300] for line in r.stdout.splitlines() if line.startswith("E ")][:2]
    last = r.stdout.strip().splitlines()[-1] if r.stdout.strip() else r.stderr[-300:]
    verdict = "fails, as it must" if r.returncode == 1 else f"DID NOT FAIL (pytest exit {r.returncode})"
    print(f"## {why}\n  {test}: {verdict}: {last}" + "".join(f"\n  {e}" for e in errors), flush=True)
    return r.returncode == 1


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("words", nargs="*", help="run only entries whose description contains one of these")
    parser.add_argument("--list", action="store_true", help="list the entries and exit")
    args = parser.parse_args()
    chosen = [b for b in BREAKS if not args.words or any(w.lower() in b[0].lower() for w in args.words)]
    if args.list:
        for why, path, _, _, test in chosen:
            print(f"{why}\n  breaks {path}; must fail: {test}")
        return 0
    dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=ROOT, capture_output=True,
                           text=True).stdout.strip()
    if dirty:
        print(f"break_on_purpose: the checkout has uncommitted changes; commit or stash them first:\n{dirty}",
              file=sys.stderr)
        return 2
    failed_as_they_must = sum(run_one(*b) for b in chosen)
    print(f"\n{failed_as_they_must} of {len(chosen)} broken promises were caught by their tests")
    return 0 if failed_as_they_must == len(chosen) else 1


if __name__ == "__main__":
    raise SystemExit(main())
