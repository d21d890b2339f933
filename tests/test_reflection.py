"""Self-reflection: the plan is checked against the predicted objects (never the truth) and a
colliding answer is replaced by the nearest collision-free candidate, or kept when there is none."""

from __future__ import annotations

import numpy as np
import pytest

from gptdriver.dataset.predictions import read_predictions, write_predictions
from gptdriver.evaluation.collision import trajectory_collisions
from gptdriver.evaluation.evaluate import evaluate_plans
from gptdriver.frames.categories import ROAD_USERS
from gptdriver.frames.collision import futures_object_steps, object_steps, predicted_futures
from gptdriver.frames.plan import Plan
from gptdriver.frames.types import FUTURE_TIMES
from gptdriver.language import formatting
from gptdriver.language.chat import ChatPrompt, Completion, chat_prompt
from gptdriver.planners.lm.planner import LanguageModelPlanner
from gptdriver.planners.reflection import (
    DEFAULT_EGO_MARGIN_M,
    PredictedCollisions,
    braked,
    follow_up_question,
    stopping_tail,
)
from gptdriver.testing import make_frame

SPEED = 10.0
STRAIGHT = np.column_stack([np.zeros(6), SPEED * FUTURE_TIMES])  # (6, 2): 5 .. 30 m ahead
# A lane change to the left, 3.5 m over: passes a car parked 15 m ahead in the ego's lane (between
# its waypoints too: moving over 0.5 s later, it would clip the car's corner at 1.1 s).
LEFT = np.column_stack([[-1.0, -2.5, -3.5, -3.5, -3.5, -3.5], SPEED * FUTURE_TIMES])
RIGHT = np.column_stack([[1.5, 3.5, 5.0, 5.0, 5.0, 5.0], SPEED * FUTURE_TIMES])
NUDGE = STRAIGHT + np.array([0.4, 0.0])  # still through the parked car
PARKED_AHEAD = {"xy": (0.0, 15.0), "predicted": np.tile([0.0, 15.0], (6, 1))}


def answer(trajectory: np.ndarray) -> str:
    return "Meta Action: MOVE FORWARD\nTrajectory:\n" + formatting.point_list(trajectory)


class AnswerBackend:
    """Answers every prompt with one trajectory, offering the given alternatives; records the prompts."""

    name = "answers"

    def __init__(self, trajectory, alternatives=(), converses=False, revised=None):
        self.trajectory, self.alternatives, self.converses, self.revised = (
            trajectory,
            tuple(alternatives),
            converses,
            revised,
        )
        self.prompts: list[list[ChatPrompt]] = []

    def complete(self, prompts, *, reasoning=True):
        self.prompts.append(list(prompts))
        completions = []
        for prompt in prompts:
            second = bool(prompt.exemplars)  # a second turn continues the first
            trajectory = self.revised if second else self.trajectory
            completions.append(
                Completion(answer(trajectory), 100, 20, 0.1, alternatives=() if second else self.alternatives)
            )
        return completions


def plan_one(frame, backend, **options) -> Plan:
    (plan,) = LanguageModelPlanner(backend, **options).plan([frame.observation])
    return plan


def test_a_plan_through_a_predicted_car_is_replaced_by_a_collision_free_candidate():
    frame = make_frame(speed=SPEED, objects=[PARKED_AHEAD])
    plan = plan_one(frame, AnswerBackend(STRAIGHT, alternatives=[("meta action CHANGE LANE TO LEFT", LEFT)]))
    np.testing.assert_allclose(plan.trajectory, LEFT)
    assert PredictedCollisions(frame.observation).first_hit(plan.trajectory) is None
    record = plan.reflection
    assert record.replaced_by == "meta action CHANGE LANE TO LEFT" and record.changed
    assert (record.object_index, record.category, record.position, record.time_s) == (0, "car", (0.0, 15.0), 1.0)
    assert plan.text == answer(STRAIGHT)  # the model's answer is kept as written; the record says what replaced it


def test_a_car_crossing_between_two_waypoints_is_seen():
    """Entering a junction at 9 m/s with a car crossing from the right at 8 m/s, 10 m ahead (a crash
    of the closed loop's intersection): at the waypoints alone the boxes never touch (0.5 m apart in
    x at 1 s, the car has gone past at 1.5 s), but between them they overlap from 1.1 s."""
    start, velocity = np.array([12.0, 10.0]), np.array([-8.0, 0.0])
    crossing = {
        "xy": start,
        "velocity": velocity,
        "yaw": np.pi,
        "size": (5.0, 2.0),
        "predicted": start + velocity * FUTURE_TIMES[:, None],
    }
    frame = make_frame(speed=9.0, objects=[crossing])
    through = np.column_stack([np.zeros(6), 9.0 * FUTURE_TIMES])
    at_waypoints = trajectory_collisions(
        through[None],
        futures_object_steps(frame.observation.objects, predicted_futures(frame.observation.objects), ROAD_USERS),
        "exact",
    )
    assert not at_waypoints.any()
    hit = PredictedCollisions(frame.observation).first_hit(through)
    assert (hit.object_index, hit.time_s, hit.while_stopping) == (0, 1.1, False)
    np.testing.assert_allclose(hit.position, start + 1.1 * velocity)
    plan = plan_one(frame, AnswerBackend(through))
    assert plan.reflection.time_s == 1.1 and plan.reflection.replaced_by.startswith("braking")
    assert PredictedCollisions(frame.observation).first_hit(plan.trajectory) is None


def test_the_ego_box_keeps_a_margin_on_every_side():
    """A car parked beside the path, its box 0.3 m from the ego's (centre 2.2 m to the left, 1.9 m
    wide), is closer than the default margin: the check fires, though the boxes never touch. 0.6 m
    off (centre 2.5 m left), it does not; with no margin, neither does."""
    assert DEFAULT_EGO_MARGIN_M == 0.5
    for offset, fires in ((-2.2, True), (-2.5, False)):
        beside = {"xy": (offset, 15.0), "predicted": np.tile([offset, 15.0], (6, 1))}
        frame = make_frame(speed=SPEED, objects=[beside])
        assert not trajectory_collisions(STRAIGHT[None], object_steps([frame], ROAD_USERS), "exact").any()
        assert (PredictedCollisions(frame.observation).first_hit(STRAIGHT) is not None) == fires
        assert PredictedCollisions(frame.observation, margin_m=0.0).first_hit(STRAIGHT) is None
        # The planner's option reaches the check: with no margin the close car is no reason to re-plan.
        loose = plan_one(frame, AnswerBackend(STRAIGHT), reflection_margin_m=0.0)
        assert loose.reflection is None
        assert (plan_one(frame, AnswerBackend(STRAIGHT)).reflection is not None) == fires


def test_a_margin_out_of_range_is_refused():
    from gptdriver.errors import GptDriverError
    from gptdriver.planners.lm.decoding import DecodingConfig

    assert DecodingConfig().reflection_margin_m == DEFAULT_EGO_MARGIN_M
    for bad in (-0.1, 5.5):
        with pytest.raises(GptDriverError, match="reflection_margin_m is metres from 0 to 5"):
            DecodingConfig(reflection_margin_m=bad)


def test_a_clean_plan_is_untouched():
    frame = make_frame(speed=SPEED, objects=[{"xy": (-3.5, 15.0), "predicted": np.tile([-3.5, 15.0], (6, 1))}])
    plan = plan_one(frame, AnswerBackend(STRAIGHT, alternatives=[("meta action CHANGE LANE TO LEFT", LEFT)]))
    np.testing.assert_array_equal(plan.trajectory, np.round(STRAIGHT, 2))
    assert plan.reflection is None


def test_the_truth_is_never_read():
    # The car is in the next lane and predicted to stay there; the truth has it cut in ahead: nothing fires...
    in_the_next_lane = np.tile([-3.5, 15.0], (6, 1))
    truth_only = make_frame(
        speed=SPEED, objects=[{"xy": (-3.5, 15.0), "future": STRAIGHT * 0 + [0.0, 15.0], "predicted": in_the_next_lane}]
    )
    assert trajectory_collisions(STRAIGHT[None], object_steps([truth_only], ROAD_USERS), "exact").any()
    plan = plan_one(truth_only, AnswerBackend(STRAIGHT, alternatives=[("left", LEFT)]))
    assert plan.reflection is None and np.allclose(plan.trajectory, STRAIGHT)
    # ...and the other way round, it fires though the truth is clear.
    predicted_only = make_frame(
        speed=SPEED,
        objects=[
            {"xy": (-3.5, 15.0), "future": np.tile([-3.5, 15.0], (6, 1)), "predicted": np.tile([0.0, 15.0], (6, 1))}
        ],
    )
    assert not trajectory_collisions(STRAIGHT[None], object_steps([predicted_only], ROAD_USERS), "exact").any()
    plan = plan_one(predicted_only, AnswerBackend(STRAIGHT, alternatives=[("right", RIGHT)]))
    assert plan.reflection is not None and plan.reflection.replaced_by == "right"


def test_the_nearest_collision_free_candidate_is_chosen():
    frame = make_frame(speed=SPEED, objects=[PARKED_AHEAD])
    alternatives = [("right", RIGHT), ("nudge", NUDGE), ("left", LEFT)]  # nudge is nearest but collides
    plan = plan_one(frame, AnswerBackend(STRAIGHT, alternatives=alternatives))
    assert plan.reflection.replaced_by == "left"  # mean L2 2.92 m, right's 4.17 m
    # Without the decoder's alternatives the analytic candidates remain: only a hard stop clears the car.
    plan = plan_one(frame, AnswerBackend(STRAIGHT))
    assert plan.reflection.replaced_by == "braking 8 m/s^2"
    np.testing.assert_allclose(plan.trajectory, braked(np.round(STRAIGHT, 2), SPEED, 8.0))
    assert np.allclose(plan.trajectory[:, 0], 0) and plan.trajectory[-1, 1] == pytest.approx(SPEED**2 / 16)


def test_the_stopping_tail_brakes_along_the_last_heading_and_stays_stopped():
    tail = stopping_tail(STRAIGHT, 4.0)  # 10 m/s at 30 m: 10 t - 2 t^2, stopped after 2.5 s
    np.testing.assert_allclose(tail, np.column_stack([np.zeros(6), 30 + np.array([4.5, 8, 10.5, 12, 12.5, 12.5])]))
    diagonal = np.column_stack([FUTURE_TIMES * 3.0, FUTURE_TIMES * 4.0])  # 5 m/s heading (0.6, 0.8)
    np.testing.assert_allclose(stopping_tail(diagonal, 5.0)[-1], diagonal[-1] + 2.5 * np.array([0.6, 0.8]))
    np.testing.assert_array_equal(stopping_tail(np.tile([1.0, 2.0], (6, 1)), 4.0), np.tile([1.0, 2.0], (6, 1)))


def _car_ahead(distance_m: float, speed_mps: float) -> dict:
    ahead = distance_m + speed_mps * FUTURE_TIMES
    return {"xy": (0.0, distance_m), "velocity": (0.0, speed_mps), "predicted": np.column_stack([np.zeros(6), ahead])}


def test_a_plan_closing_on_a_slower_car_must_leave_room_to_stop():
    """At 25 m/s behind a car 60 m ahead doing 10 m/s, holding the speed is clear for the plan's 3 s,
    but braking at 4 m/s^2 after it, the car braking as hard, the gap between the boxes (10.21 m at
    3 s) closes at 15 m/s: contact at 3.68 s, seen at 3.7 s. Reflection fires, and the gentlest brake
    that leaves room to stop replaces it (braking at 2 m/s^2, the ego is still at 19.5 m/s 24 m behind
    the car at 3 s, and meets it 2 s into the stop). With the car 100 m ahead, nothing fires."""
    fast = np.column_stack([np.zeros(6), 25.0 * FUTURE_TIMES])
    frame = make_frame(speed=25.0, objects=[_car_ahead(60.0, 10.0)])
    hit = PredictedCollisions(frame.observation).first_hit(fast)
    assert (hit.time_s, hit.while_stopping) == (3.7, True)
    # The car brakes too: 94.5 m at 3.5 s, 98 m at 4 s, and 0.1 s is linear between them.
    np.testing.assert_allclose(hit.position, [0.0, 94.5 + 0.4 * 3.5])
    assert "leaves no room to stop: braking at 4 m/s^2 after its last waypoint" in follow_up_question(
        frame.observation, hit
    )
    plan = plan_one(frame, AnswerBackend(fast))
    assert plan.reflection.replaced_by == "braking 4 m/s^2" and plan.reflection.time_s == 3.7
    far = make_frame(speed=25.0, objects=[_car_ahead(100.0, 10.0)])
    assert PredictedCollisions(far.observation).first_hit(fast) is None
    assert plan_one(far, AnswerBackend(fast)).reflection is None


def test_extra_candidate_sources_join_the_candidates_and_are_called_only_when_it_fires():
    calls = []

    def proposal(observation):
        calls.append(observation.token)
        return LEFT - np.array([0.2, 0.0])

    clean = make_frame(token="clean", speed=SPEED)
    hit = make_frame(token="hit", speed=SPEED, objects=[PARKED_AHEAD])
    planner = LanguageModelPlanner(AnswerBackend(STRAIGHT), candidate_sources={"proposal": proposal})
    plans = planner.plan([clean.observation, hit.observation])
    assert calls == ["hit"] and plans[0].reflection is None and plans[1].reflection.replaced_by == "proposal"


def test_a_proposal_blend_that_meets_a_predicted_object_moves_to_the_nearest_clear_share():
    # The answer passes the parked car on the left, the proposal on the right: halfway, the blend meets it.
    clean = make_frame(token="clean", speed=SPEED)
    hit = make_frame(token="hit", speed=SPEED, objects=[PARKED_AHEAD])
    left = np.round(LEFT, 2)
    check = PredictedCollisions(hit.observation)
    share = lambda s: (1 - s) * left + s * RIGHT  # noqa: E731
    clear = [s for s in np.linspace(0, 1, 11) if check.first_hit(share(s)) is None]
    assert check.first_hit(share(0.5)) is not None and 0.0 in clear and 1.0 in clear
    nearest = min(clear, key=lambda s: (abs(s - 0.5), s))
    options = dict(candidate_sources={"proposal": lambda observation: RIGHT}, proposal_blend=0.5)
    plans = LanguageModelPlanner(AnswerBackend(LEFT), **options).plan([clean.observation, hit.observation])
    np.testing.assert_allclose(plans[0].trajectory, share(0.5))  # nothing in the way: blended
    np.testing.assert_allclose(plans[1].trajectory, share(nearest))  # the nearest share whose path is clear
    unchecked = LanguageModelPlanner(AnswerBackend(LEFT), reflection=False, **options).plan([hit.observation])
    np.testing.assert_allclose(unchecked[0].trajectory, share(0.5))  # without reflection nothing is checked
    # Where no share is clear (a proposal through the car too), the plan is reflection's, unblended.
    sources = {"proposal": lambda observation: STRAIGHT}
    wall = {"category": "bus", "xy": (0.0, 16.0), "size": (30.0, 40.0), "predicted": np.tile([0.0, 16.0], (6, 1))}
    walled = make_frame(token="wall", speed=SPEED, objects=[wall])
    (kept,) = LanguageModelPlanner(AnswerBackend(LEFT), candidate_sources=sources, proposal_blend=0.5).plan(
        [walled.observation]
    )
    (unblended,) = LanguageModelPlanner(AnswerBackend(LEFT), candidate_sources=sources).plan([walled.observation])
    np.testing.assert_allclose(kept.trajectory, unblended.trajectory)
    assert not np.allclose(kept.trajectory, share(0.5))


def test_nothing_collision_free_keeps_the_answer_and_counts_it(tmp_path):
    # A bus across the road, 30 m wide, starting 1 m ahead: every candidate meets it within 0.1 s.
    wall = {"category": "bus", "xy": (0.0, 16.0), "size": (30.0, 40.0), "predicted": np.tile([0.0, 16.0], (6, 1))}
    frame = make_frame(speed=SPEED, objects=[wall])
    plan = plan_one(frame, AnswerBackend(STRAIGHT, alternatives=[("left", LEFT)]))
    np.testing.assert_array_equal(plan.trajectory, np.round(STRAIGHT, 2))
    assert plan.reflection.replaced_by is None and not plan.reflection.changed and plan.reflection.time_s == 0.1
    result = evaluate_plans([frame], {frame.token: plan}, collision="exact")
    assert (result.reflection_fired, result.reflection_changed) == (1, 0)
    assert result.to_dict()["reflection"] == {
        "fired": 1,
        "changed": 0,
        "fired_share": 1.0,
        "changed_share": 0.0,
        "later_contact": 0,
    }
    # The record survives the predictions file; a record without one (an older file) reads as None.
    write_predictions(tmp_path / "p.jsonl", [plan, Plan(token="old", trajectory=STRAIGHT)])
    read = read_predictions(tmp_path / "p.jsonl")
    assert read[frame.token].reflection == plan.reflection and read["old"].reflection is None


def test_with_nothing_clear_the_candidate_that_meets_the_objects_latest_is_taken(tmp_path):
    """A car coming head-on in the ego's lane, 40 m ahead at 10 m/s, and no way round it: holding 10
    m/s meets it at 1.8 s; braking at 1, 2, 4 and 8 m/s^2, at 1.9, 2.0, 2.3 and 2.9 s. The hardest
    brake meets it last, so the plan takes it (the next replanning has more room), and says when."""
    oncoming = {"xy": (0.0, 40.0), "velocity": (0.0, -10.0), "yaw": -np.pi / 2}
    oncoming["predicted"] = np.column_stack([np.zeros(6), 40.0 - 10.0 * FUTURE_TIMES])
    frame = make_frame(speed=SPEED, objects=[oncoming])
    check = PredictedCollisions(frame.observation)
    answer_hit = check.first_hit(STRAIGHT)
    contacts = [check.first_hit(braked(STRAIGHT, SPEED, d)).time_s for d in (1.0, 2.0, 4.0, 8.0)]
    assert (answer_hit.time_s, contacts) == (1.8, [1.9, 2.0, 2.3, 2.9])
    plan = plan_one(frame, AnswerBackend(STRAIGHT))
    assert plan.reflection.replaced_by == "braking 8 m/s^2" and plan.reflection.changed
    assert plan.reflection.time_s == answer_hit.time_s  # the answer's contact, as before
    assert plan.reflection.contact_s == contacts[-1] == check.first_hit(plan.trajectory).time_s
    # A clean candidate still wins over a late one, and says no contact.
    swerve = plan_one(frame, AnswerBackend(STRAIGHT, alternatives=[("left", LEFT)]))
    assert swerve.reflection.replaced_by == "left" and swerve.reflection.contact_s is None
    write_predictions(tmp_path / "p.jsonl", [plan])
    assert read_predictions(tmp_path / "p.jsonl")[frame.token].reflection == plan.reflection
    counted = evaluate_plans([frame], {frame.token: plan}, collision="exact").to_dict()["reflection"]
    assert (counted["fired"], counted["changed"], counted["later_contact"]) == (1, 1, 1)


def test_no_reflection_leaves_plans_exactly_as_answered():
    frame = make_frame(speed=SPEED, objects=[PARKED_AHEAD])
    backend = AnswerBackend(STRAIGHT, alternatives=[("left", LEFT)])
    off = plan_one(frame, backend, reflection=False)
    on = plan_one(frame, backend)
    assert off.reflection is None and np.array_equal(off.trajectory, np.round(STRAIGHT, 2))
    assert off.text == on.text and on.reflection is not None and not np.array_equal(on.trajectory, off.trajectory)


def test_a_chat_model_is_asked_again_naming_the_object_and_the_time():
    frame = make_frame(speed=SPEED, objects=[PARKED_AHEAD])
    backend = AnswerBackend(STRAIGHT, converses=True, revised=RIGHT)
    plan = plan_one(frame, backend)
    first, second = backend.prompts
    (question,) = second
    assert question.exemplars[-1] == (first[0].user, answer(STRAIGHT))  # the conversation goes on
    assert question.user == follow_up_question(
        frame.observation, PredictedCollisions(frame.observation).first_hit(STRAIGHT)
    )
    assert "car now at (0.00,15.00)" in question.user and "at 1 s" in question.user
    np.testing.assert_allclose(plan.trajectory, RIGHT)
    assert plan.reflection.replaced_by == "second turn" and plan.reflection.first_answer == answer(STRAIGHT)
    assert plan.text == answer(RIGHT) and (plan.prompt_tokens, plan.completion_tokens) == (200, 40)


def test_a_revised_answer_that_still_collides_gives_way_to_the_candidates():
    frame = make_frame(speed=SPEED, objects=[PARKED_AHEAD])
    plan = plan_one(frame, AnswerBackend(STRAIGHT, converses=True, revised=NUDGE))
    assert plan.reflection.replaced_by == "braking 8 m/s^2" and plan.text == answer(STRAIGHT)


def test_a_predicted_box_heads_where_its_prediction_moves():
    # A car now heading along the ego (yaw pi/2), predicted to cross from the right (-x): its box
    # turns across the road, so it blocks the ego's lane 3 m to its side.
    crossing = np.column_stack([6.0 - 4.0 * np.arange(1, 7), np.full(6, 12.0)])
    frame = make_frame(speed=SPEED, objects=[{"xy": (6.0, 12.0), "predicted": crossing}])
    futures = predicted_futures(frame.observation.objects)
    np.testing.assert_allclose(futures.yaw[0], np.pi)
    stopped = make_frame(objects=[{"xy": (6.0, 12.0), "predicted": np.tile([6.0, 12.0], (6, 1))}])
    np.testing.assert_allclose(predicted_futures(stopped.observation.objects).yaw[0], np.pi / 2)
    table = futures_object_steps(frame.observation.objects, predicted_futures(frame.observation.objects), ROAD_USERS)
    assert table.length.tolist() == [4.5] * 6 and table.obj.tolist() == [0] * 6


def test_static_objects_and_unknown_predictions_are_not_avoided():
    cone = {"category": "trafficcone", "xy": (0.0, 15.0), "size": (0.5, 0.5), "predicted": np.tile([0.0, 15.0], (6, 1))}
    unknown = dict(PARKED_AHEAD, predicted_mask=np.zeros(6, bool))
    for objects in ([cone], [unknown]):
        frame = make_frame(speed=SPEED, objects=objects)
        assert plan_one(frame, AnswerBackend(STRAIGHT)).reflection is None


def test_the_embedded_model_plans_the_same_texts_with_and_without_reflection():
    """On the shipped checkpoint: reflection changes trajectories only where the answer hits a
    predicted car, never a token of the answers; the weighed meta actions are among the candidates."""
    from gptdriver.planners.lm.decoding import DecodingConfig
    from gptdriver.planners.spec import load_language_planner

    # The answers alone: a proposal blend moves plans of its own (tested above).
    planner = load_language_planner("embedded", DecodingConfig(reflection=False, proposal_blend=0.0))
    frames = [
        make_frame(
            token=f"car-{distance}",
            speed=SPEED,
            objects=[{"xy": (0.0, distance), "predicted": np.tile([0.0, distance], (6, 1))}],
        )
        for distance in (9.0, 14.0, 20.0, 45.0)
    ]
    observations = [frame.observation for frame in frames]
    completions = planner.backend.complete([chat_prompt(o, planner.encoder) for o in observations])
    assert all(label.startswith("meta action ") for c in completions for label, _ in c.alternatives)
    off = planner.plan(observations)
    planner.reflection = True
    on = planner.plan(observations)
    assert [p.text for p in on] == [p.text for p in off]
    assert any(p.reflection is not None and p.reflection.changed for p in on)
    for before, after, observation in zip(off, on, observations):
        if after.reflection is None:
            np.testing.assert_array_equal(after.trajectory, before.trajectory)
            assert PredictedCollisions(observation).first_hit(before.trajectory) is None
        elif after.reflection.contact_s is None and after.reflection.changed:
            assert PredictedCollisions(observation).first_hit(after.trajectory) is None
        elif after.reflection.changed:  # nothing clear: it meets the object later than the answer did
            assert PredictedCollisions(observation).first_hit(after.trajectory).time_s == after.reflection.contact_s
            assert after.reflection.contact_s > after.reflection.time_s


def test_the_server_answers_the_reflection_record_with_the_plan():
    from gptdriver.serving.schemas import PlanResponse

    frame = make_frame(speed=SPEED, objects=[PARKED_AHEAD])
    plan = plan_one(frame, AnswerBackend(STRAIGHT, alternatives=[("left", LEFT)]))
    body = PlanResponse.from_plan(plan).model_dump(mode="json")
    assert body["reflection"] == {
        "object_index": 0,
        "category": "car",
        "position": [0.0, 15.0],
        "time_s": 1.0,
        "replaced_by": "left",
    }
    np.testing.assert_allclose(body["trajectory"], LEFT)
