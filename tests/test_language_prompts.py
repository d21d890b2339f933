"""The prompt encoder: GPT-Driver's exact user/assistant text for a cache entry, filtering, options."""

from dataclasses import replace

import numpy as np
import pytest

from gptdriver.errors import GptDriverError
from gptdriver.language.chat import ChatPrompt, build_chat, chat_prompt
from gptdriver.language.prompts import PromptConfig, PromptEncoder
from gptdriver.language.reasoning import assistant_message
from gptdriver.sources.gptdriver_cache.convert import frame_from_cache_entry
from gptdriver.testing import make_frame


def _cache_entry() -> dict:
    """A small GPT-Driver cache entry (float32, as published), written by hand.

    Objects (VAD boxes x, y, z, w, l, h, yaw; per-step future offsets):
      0 car ahead in the ego lane, 1 m/step forward -> listed, notable at 0.5 s
      1 pedestrian on the left, known for 3 steps -> listed, "unknown location"
      2 truck behind, staying behind -> dropped
      3 barrier 25 m ahead -> dropped (beyond 20 m)
      4 car behind-left overtaking -> listed (its future is ahead), never in the safe zone
      5 bicycle drifting beyond x = 20 m -> dropped
      6 traffic cone just ahead-right -> listed, notable at 0.0 s
    """
    names = [
        "vehicle.car",
        "human.pedestrian.adult",
        "vehicle.truck",
        "movable_object.barrier",
        "vehicle.car",
        "vehicle.bicycle",
        "movable_object.trafficcone",
    ]
    boxes = [
        [0.5, 9.0, 0.0, 1.9, 4.5, 1.5, 0.0],
        [-4.0, 3.0, 0.0, 0.6, 0.7, 1.8, 0.0],
        [3.5, -10.0, 0.0, 2.5, 9.0, 3.0, 0.0],
        [1.0, 25.0, 0.0, 0.5, 2.0, 1.0, 0.0],
        [-3.0, -2.0, 0.0, 1.9, 4.5, 1.5, 0.0],
        [15.0, 5.0, 0.0, 0.6, 1.8, 1.2, 0.0],
        [1.5, 4.0, 0.0, 0.4, 0.4, 0.8, 0.0],
    ]
    step = np.array(
        [
            [0.0, 1.0],
            [0.5, 0.0],
            [0.0, 0.5],
            [0.0, 0.0],
            [0.0, 3.0],
            [1.5, 0.0],
            [0.0, 0.0],
        ]
    )
    offsets = np.repeat(step[:, None, :], 6, axis=1)
    masks = np.ones((7, 6))
    masks[1, 3:] = 0
    offsets[1, 3:] = 0.0  # the cache stores zero offsets where the future is unknown
    history = np.array([[-1.0, -12.5], [-0.75, -9.5], [-0.5, -6.25], [-0.25, -3.0], [0.0, 0.0]])
    future = np.array([[0, 0], [-0.1, 3.0], [-0.3, 5.9], [-0.7, 8.7], [-1.3, 11.4], [-2.1, 14.0], [-3.1, 16.5]])
    f32 = np.float32
    return {
        "gt_boxes": np.array(boxes, dtype=f32),
        "gt_names": np.array(names),
        "gt_agent_fut_trajs": offsets.reshape(7, 12).astype(f32),
        "gt_agent_fut_masks": masks.astype(f32),
        # vx, vy, CAN accel x, y, yaw rate, length, width, CAN speed, curvature
        "gt_ego_lcf_feat": np.array([0.02, 6.0, 0.1, -0.2, 0.01, 4.084, 1.85, 5.98, 0.002], dtype=f32),
        "gt_ego_his_trajs": history.astype(f32),
        "gt_ego_his_diff": np.diff(history, axis=0).astype(f32),
        "gt_ego_fut_trajs": future.astype(f32),
        "gt_ego_fut_diff": np.diff(future, axis=0).astype(f32),
        "gt_ego_fut_cmd": np.array([0, 1, 0], dtype=f32),
    }


EXPECTED_USER = """
Perception and Prediction:
 - car at (0.50,9.00), moving to (0.50,15.00).
 - adult at (-4.00,3.00), moving to unknown location.
 - car at (-3.00,-2.00), moving to (-3.00,16.00).
 - trafficcone at (1.50,4.00), moving to (1.50,4.00).
Ego-States:
 - Velocity (vx,vy): (0.01,3.00)
 - Heading Angular Velocity (v_yaw): (0.01)
 - Acceleration (ax,ay): (0.00,-0.25)
 - Can Bus: (0.10,-0.20)
 - Heading Speed: (2.99)
 - Steering: (0.00)
Historical Trajectory (last 2 seconds): [(-1.00,-12.50), (-0.75,-9.50), (-0.50,-6.25), (-0.25,-3.00)]
Mission Goal: LEFT
"""

EXPECTED_TRAJECTORY = "[(-0.10,3.00), (-0.30,5.90), (-0.70,8.70), (-1.30,11.40), (-2.10,14.00), (-3.10,16.50)]"

EXPECTED_ASSISTANT = (
    "Thoughts:\n"
    " - Notable Objects from Perception: car at (0.50,9.00)\n"
    "   Potential Effects from Prediction: within the safe zone of the ego-vehicle at the 0.5-second timestep\n"
    " - Notable Objects from Perception: trafficcone at (1.50,4.00)\n"
    "   Potential Effects from Prediction: within the safe zone of the ego-vehicle at the 0.0-second timestep\n"
    "Meta Action: CHANGE LANE TO LEFT WITH A CONSTANT SPEED\n"
    "Trajectory:\n" + EXPECTED_TRAJECTORY
)


@pytest.fixture
def cache_frame():
    return frame_from_cache_entry("tok-fidelity", _cache_entry())


def test_user_message_matches_gptdriver_byte_for_byte(cache_frame):
    assert PromptEncoder().user_message(cache_frame.observation) == EXPECTED_USER


def test_assistant_message_matches_gptdriver_byte_for_byte(cache_frame):
    assert assistant_message(cache_frame) == EXPECTED_ASSISTANT
    assert assistant_message(cache_frame, reasoning=False) == EXPECTED_TRAJECTORY


def test_build_chat_joins_the_three_messages(cache_frame):
    encoder = PromptEncoder()
    example = build_chat(cache_frame, encoder)
    assert (example.user, example.assistant) == (EXPECTED_USER, EXPECTED_ASSISTANT)
    assert [m["role"] for m in example.messages()] == ["system", "user", "assistant"]
    assert example.prompt() == chat_prompt(cache_frame.observation, encoder)
    assert isinstance(example.prompt(), ChatPrompt)
    assert build_chat(cache_frame, encoder, reasoning=False).assistant == EXPECTED_TRAJECTORY


def _objects_in_prompt(frame, **config) -> list[str]:
    lines = PromptEncoder(PromptConfig(**config)).user_message(frame.observation).splitlines()
    return [line for line in lines if line.startswith(" - ") and " at (" in line]


def test_objects_behind_and_beyond_range_are_dropped():
    frame = make_frame(
        objects=[
            {"xy": (0.5, 12.0)},  # dead ahead, static
            {"xy": (3.5, -8.0), "velocity": (0.0, 1.0)},  # behind, stays behind
            {"xy": (3.5, -3.0), "velocity": (0.0, 4.0)},  # behind now, ahead later: kept
            {"xy": (0.0, 30.0)},  # beyond 20 m
            {"xy": (-19.0, 5.0), "velocity": (-1.0, 0.0)},  # leaves the 20 m square
        ]
    )
    assert _objects_in_prompt(frame) == [
        " - car at (0.50,12.00), moving to (0.50,12.00).",
        " - car at (3.50,-3.00), moving to (3.50,9.00).",
    ]
    # A wider perception range brings the far objects back.
    assert len(_objects_in_prompt(frame, perception_range_m=40.0)) == 4


def test_unknown_final_prediction_and_full_prediction_option():
    mask = [True, True, False, True, True, False]
    frame = make_frame(objects=[{"category": "vehicle.bus.rigid", "xy": (2.0, 6.0), "predicted_mask": mask}])
    assert _objects_in_prompt(frame) == [" - rigid at (2.00,6.00), moving to unknown location."]
    full = _objects_in_prompt(frame, full_prediction=True)
    assert full == [
        " - rigid at (2.00,6.00). Future trajectory: "
        "[(2.00,6.00), (2.00,6.00), (UN,UN), (2.00,6.00), (2.00,6.00), (UN,UN)]"
    ]


def test_ego_states_use_metres_per_step_and_history_acceleration():
    frame = make_frame(speed=10.0, acceleration=2.0)
    user = PromptEncoder().user_message(frame.observation)
    assert " - Velocity (vx,vy): (0.00,5.00)\n" in user
    # Step displacements grow by a * dt^2 = 0.5 m per step.
    assert " - Acceleration (ax,ay): (0.00,0.50)\n" in user
    assert user.endswith("Mission Goal: FORWARD\n")
    assert "Perception and Prediction:\nEgo-States:\n" in user  # no objects, empty section


def test_system_message_variants_and_custom_file(tmp_path):
    full = PromptEncoder().system_message()
    short = PromptEncoder(PromptConfig(system_variant="short")).system_message()
    for text in (full, short):
        assert "[(x1,y1), (x2,y2), ... , (x6,y6)]" in text
        assert "Meta Action" in text
    assert "x-axis" in full and "0.5 seconds" in full and "Mission Goal" in full
    assert len(short) < len(full)
    assert "Meta Action" not in PromptEncoder().system_message(reasoning=False)
    assert "(UN,UN)" in PromptEncoder(PromptConfig(full_prediction=True)).system_message()

    custom = tmp_path / "system.txt"
    custom.write_text("Plan a trajectory.\n")
    assert PromptEncoder(PromptConfig(system_prompt_path=custom)).system_message() == "Plan a trajectory.\n"


@pytest.mark.parametrize(
    "config, message",
    [
        ({"system_variant": "long"}, "unknown system prompt variant"),
        ({"perception_range_m": 0.0}, "perception range"),
        ({"perception_range_m": float("nan")}, "perception range"),
        ({"system_prompt_path": "/nonexistent/system.txt"}, "not found"),
    ],
)
def test_bad_prompt_config_is_a_clear_error(config, message):
    with pytest.raises(GptDriverError, match=message):
        PromptEncoder(PromptConfig(**config))


def test_empty_system_prompt_file_is_an_error(tmp_path):
    empty = tmp_path / "empty.txt"
    empty.write_text("  \n")
    with pytest.raises(GptDriverError, match="empty"):
        PromptEncoder(PromptConfig(system_prompt_path=empty))


def test_motion_hint_adds_the_constant_velocity_rollout_only_when_asked():
    from gptdriver.language.prompts import MOTION_HINT_SECTION, PromptConfig, PromptEncoder
    from gptdriver.testing import make_frame

    observation = make_frame(speed=8.0).observation
    plain = PromptEncoder(PromptConfig()).user_message(observation)
    hinted = PromptEncoder(PromptConfig(motion_hint=True)).user_message(observation)
    assert MOTION_HINT_SECTION not in plain
    line = next(text for text in hinted.splitlines() if text.startswith(MOTION_HINT_SECTION))
    assert line.endswith("[(0.00,4.00), (0.00,8.00), (0.00,12.00), (0.00,16.00), (0.00,20.00), (0.00,24.00)]")
    # The hint sits before the mission goal and leaves every other line as it was.
    assert [text for text in hinted.splitlines() if text != line] == plain.splitlines()


def test_every_number_of_prompt_and_answer_has_two_decimals():
    import re

    from gptdriver.language.parser import parse_output

    frame = make_frame(
        speed=8.3, acceleration=-0.7, objects=[{"xy": (0.4, 9.27)}, {"xy": (-3.61, 2.05), "velocity": (0.0, 3.3)}]
    )
    example = build_chat(frame, PromptEncoder(PromptConfig(motion_hint=True)))
    numbers = re.compile(r"-?\d+\.(\d+)")
    assert "Notable Objects" in example.assistant and "at (" in example.assistant  # the thoughts name objects too
    written = numbers.findall(example.user) + numbers.findall(example.assistant.split("Trajectory:")[-1])
    assert written and {len(fraction) for fraction in written} == {2}
    notable = [line for line in example.assistant.splitlines() if " at (" in line]
    assert notable and all(re.search(r"\(-?\d+\.\d{2},-?\d+\.\d{2}\)", line) for line in notable)
    np.testing.assert_allclose(parse_output(example.assistant).trajectory, frame.truth.future, atol=0.005 + 1e-9)


def test_a_frame_s_map_leaves_the_paper_prompt_byte_for_byte_unchanged(cache_frame):
    from gptdriver.testing.factory import straight_road_map

    mapped = replace(cache_frame.observation, road_map=straight_road_map())
    encoder = PromptEncoder()
    assert encoder.user_message(mapped) == EXPECTED_USER
    assert encoder.system_message() == PromptEncoder(PromptConfig(map_section=False)).system_message()
    assert "Map" not in encoder.system_message()


def test_map_section_adds_the_route_rollout_and_adjacent_lanes_before_the_goal():
    from gptdriver.frames.roadmap import Lane, RoadMap
    from gptdriver.language.prompts import ADJACENT_LINE, MAP_SECTION, MISSION_GOAL_SECTION, ROUTE_LINE
    from gptdriver.testing.factory import straight_road_map

    observation = make_frame(speed=8.0, road_map=straight_road_map(lanes=3, width=4.0, ego_lane=1)).observation
    plain = PromptEncoder(PromptConfig()).user_message(observation)
    mapped = PromptEncoder(PromptConfig(map_section=True)).user_message(observation)
    lines = mapped.splitlines()
    start = lines.index(MAP_SECTION)
    assert (
        lines[start + 1]
        == ROUTE_LINE + " [(0.00,4.00), (0.00,8.00), (0.00,12.00), (0.00,16.00), (0.00,20.00), (0.00,24.00)]"
    )
    assert lines[start + 2] == ADJACENT_LINE + " [-4.00, 4.00]"
    assert lines[start + 3].startswith(MISSION_GOAL_SECTION)
    assert lines[:start] + lines[start + 3 :] == plain.splitlines()
    assert "5. Map:" in PromptEncoder(PromptConfig(map_section=True)).system_message()
    # Without a map, or a route, the section says so rather than inventing one.
    bare = PromptEncoder(PromptConfig(map_section=True)).user_message(make_frame().observation)
    assert f"{MAP_SECTION} unknown\n{MISSION_GOAL_SECTION}" in bare
    lone = RoadMap(lanes=(Lane("a", np.array([[10.0, -5.0], [10.0, 50.0]]), 3.5),))
    routeless = PromptEncoder(PromptConfig(map_section=True)).user_message(make_frame(road_map=lone).observation)
    assert f"{ROUTE_LINE} unknown\n{ADJACENT_LINE} [10.00]\n" in routeless


def test_memory_off_leaves_the_paper_prompt_byte_for_byte_unchanged(cache_frame):
    def never_asked(observation, k):
        raise AssertionError("the memory was read with the memory section off")

    encoder = PromptEncoder(PromptConfig(memory_k=0), experiences=never_asked)
    assert encoder.user_message(cache_frame.observation) == EXPECTED_USER
    assert encoder.system_message() == PromptEncoder().system_message()
    assert "Experience Memory" not in encoder.system_message()


def test_memory_section_lists_the_past_scenes_before_the_goal_and_numbers_its_input():
    from gptdriver.language.prompts import MEMORY_LINE, MEMORY_SECTION, MISSION_GOAL_SECTION
    from gptdriver.testing.factory import straight_road_map

    asked = []

    def experiences(observation, k):
        asked.append((observation.token, k))
        return [
            (np.column_stack([np.zeros(6), 4.0 * np.arange(1, 7)]), "MOVE FORWARD WITH A CONSTANT SPEED"),
            (np.column_stack([np.full(6, -0.5), 3.0 * np.arange(1, 7)]), "CHANGE LANE TO LEFT WITH A DECELERATION"),
        ][:k]

    observation = make_frame(token="now", speed=8.0, road_map=straight_road_map()).observation
    for map_section in (False, True):
        plain = PromptEncoder(PromptConfig(map_section=map_section)).user_message(observation)
        encoder = PromptEncoder(PromptConfig(map_section=map_section, memory_k=2), experiences)
        lines = encoder.user_message(observation).splitlines()
        start = lines.index(MEMORY_SECTION)
        assert lines[start + 1] == (
            f"{MEMORY_LINE} [(0.00,4.00), (0.00,8.00), (0.00,12.00), (0.00,16.00), (0.00,20.00), (0.00,24.00)] "
            "(MOVE FORWARD WITH A CONSTANT SPEED)"
        )
        assert lines[start + 2].startswith(f"{MEMORY_LINE} [(-0.50,3.00),")
        assert lines[start + 2].endswith("(CHANGE LANE TO LEFT WITH A DECELERATION)")
        assert lines[start + 3].startswith(MISSION_GOAL_SECTION)
        assert lines[:start] + lines[start + 3 :] == plain.splitlines()  # nothing else changes
        system = encoder.system_message()
        assert ("6. Experience Memory:" if map_section else "5. Experience Memory:") in system
        assert system.replace(system[system.index(f"{5 + map_section}. Experience") :].split("\n")[0] + "\n", "") == (
            PromptEncoder(PromptConfig(map_section=map_section)).system_message()
        )
    assert asked == [("now", 2), ("now", 2)]


def test_memory_section_errors():
    with pytest.raises(GptDriverError, match="0 or more past scenes"):
        PromptConfig(memory_k=-1)
    with pytest.raises(GptDriverError, match="needs an experience memory"):
        PromptEncoder(PromptConfig(memory_k=1))
