"""Fine-tuning export, prompt and token inspection: library and CLI, good input and bad."""

import json

import numpy as np
import pytest
from pydantic import TypeAdapter

from gptdriver.cli import main
from gptdriver.dataset import load_dataset, write_dataset
from gptdriver.frames.types import Frame, GroundTruth
from gptdriver.language.chat import build_chat
from gptdriver.language.export import TOKENS_PER_EXAMPLE, TOKENS_PER_MESSAGE, export_chat_jsonl, training_frames
from gptdriver.language.prompts import PromptConfig, PromptEncoder
from gptdriver.language.tokens import coordinate_pieces, load_tokenizer, section_token_counts
from gptdriver.testing import make_frame

N_SCENES, FRAMES_PER_SCENE = 6, 3
INCOMPLETE_TOKEN = "scene-5-frame-2"


def _frames() -> list[Frame]:
    frames = []
    for scene in range(N_SCENES):
        for step in range(FRAMES_PER_SCENE):
            frame = make_frame(
                token=f"scene-{scene}-frame-{step}",
                scene_id=f"scene-{scene}",
                speed=6.0 + scene,
                objects=[
                    {"xy": (0.4, 9.0 + step), "velocity": (0.0, 2.0)},
                    {"category": "human.pedestrian.adult", "xy": (-4.5, 6.0), "velocity": (0.5, 0.0)},
                    {"category": "vehicle.truck", "xy": (3.6, -9.0)},
                ],
            )
            if frame.token == INCOMPLETE_TOKEN:
                truth = frame.truth
                frame = Frame.build(
                    frame.observation,
                    GroundTruth(
                        future=truth.future,
                        future_mask=np.array([True, True, True, False, False, False]),
                        object_future=truth.object_future,
                        object_future_mask=truth.object_future_mask,
                        object_future_yaw=truth.object_future_yaw,
                    ),
                )
            frames.append(frame)
    return frames


@pytest.fixture(scope="module")
def dataset_dir(tmp_path_factory):
    path = tmp_path_factory.mktemp("language") / "data"
    write_dataset(path, _frames(), source="test", seed=0)
    return path


def _run(capsys, *argv) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _read_jsonl(path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def test_openai_export_validates_against_the_sdk_types(dataset_dir, tmp_path, capsys):
    from openai.types.chat import ChatCompletionMessageParam

    out = tmp_path / "train.jsonl"
    code, stdout, _ = _run(capsys, "export", dataset_dir, "--format", "openai", "--split", "all", "--out", out)
    assert code == 0
    rows = _read_jsonl(out)
    assert len(rows) == N_SCENES * FRAMES_PER_SCENE - 1  # the frame without a full future is skipped
    assert "skipped 1 frames whose human future is incomplete" in stdout
    adapter = TypeAdapter(list[ChatCompletionMessageParam])
    for row in rows:
        assert set(row) == {"messages"}
        messages = adapter.validate_python(row["messages"])
        assert [m["role"] for m in messages] == ["system", "user", "assistant"]
        assert row["messages"][2]["content"].startswith("Thoughts:\n")
    # The first line is exactly the chat of the first frame.
    frame = load_dataset(dataset_dir).frames[0]
    assert rows[0]["messages"] == build_chat(frame, PromptEncoder()).messages()


def test_export_reports_tokens_and_cost(dataset_dir, tmp_path, capsys):
    out = tmp_path / "train.jsonl"
    code, stdout, _ = _run(capsys, "export", dataset_dir, "--split", "train", "--out", out, "--price-per-million", "10")
    assert code == 0
    tokenizer = load_tokenizer("cl100k")
    rows = _read_jsonl(out)
    total = sum(len(tokenizer.encode(m["content"])) for row in rows for m in row["messages"])
    total += len(rows) * (3 * TOKENS_PER_MESSAGE + TOKENS_PER_EXAMPLE)
    assert f"total {total:,} " in stdout
    assert f"${total * 10 / 1e6:,.2f} per epoch at $10.00 per million tokens" in stdout


def test_hf_export_loads_with_datasets(dataset_dir, tmp_path, capsys):
    import datasets

    out = tmp_path / "train_hf.jsonl"
    code, _, _ = _run(capsys, "export", dataset_dir, "--format", "hf", "--split", "all", "--no-reasoning", "--out", out)
    assert code == 0
    loaded = datasets.load_dataset("json", data_files=str(out), split="train")
    assert len(loaded) == N_SCENES * FRAMES_PER_SCENE - 1
    assert set(loaded.column_names) == {"messages", "token", "scene_id"}
    first = loaded[0]
    assert [m["role"] for m in first["messages"]] == ["system", "user", "assistant"]
    assert first["messages"][2]["content"].startswith("[(")  # trajectory only
    assert "Meta Action" not in first["messages"][0]["content"]


def test_fraction_samples_whole_scenes(dataset_dir, tmp_path):
    dataset = load_dataset(dataset_dir)
    half = training_frames(dataset, "all", fraction=0.5, seed=3)
    scenes = {f.scene_id for f in half}
    assert len(scenes) == N_SCENES // 2
    assert len(half) == sum(1 for f in dataset.frames if f.scene_id in scenes)  # no scene split up
    assert {f.scene_id for f in training_frames(dataset, "all", fraction=0.5, seed=3)} == scenes
    summary = export_chat_jsonl(half, tmp_path / "half.jsonl")
    assert summary.scenes == len(scenes) and summary.tokens is None


def test_export_system_prompt_file_replaces_the_system_message(dataset_dir, tmp_path, capsys):
    system = tmp_path / "system.txt"
    system.write_text("You plan trajectories.")
    out = tmp_path / "custom.jsonl"
    assert _run(capsys, "export", dataset_dir, "--split", "all", "--system-prompt", system, "--out", out)[0] == 0
    assert {row["messages"][0]["content"] for row in _read_jsonl(out)} == {"You plan trajectories."}


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--format", "xml"], "unknown export format 'xml'"),
        (["--split", "test"], "no split 'test'"),
        (["--fraction", "0"], "fraction must be in (0, 1]"),
        (["--system-prompt", "/nonexistent.txt"], "system prompt file not found"),
        (["--system-variant", "long"], "unknown system prompt variant"),
        (["--price-per-million", "-1"], "--price-per-million"),
    ],
)
def test_export_errors_are_one_line(dataset_dir, tmp_path, capsys, extra, message):
    code, _, stderr = _run(capsys, "export", dataset_dir, "--out", tmp_path / "x.jsonl", *extra)
    assert code == 1
    assert message in stderr and "Traceback" not in stderr
    assert len(stderr.strip().splitlines()) == 1
    assert not (tmp_path / "x.jsonl").exists()


def test_export_refuses_to_overwrite_without_flag(dataset_dir, tmp_path, capsys):
    out = tmp_path / "train.jsonl"
    assert _run(capsys, "export", dataset_dir, "--out", out)[0] == 0
    code, _, stderr = _run(capsys, "export", dataset_dir, "--out", out)
    assert code == 1 and "already exists" in stderr
    assert _run(capsys, "export", dataset_dir, "--out", out, "--overwrite")[0] == 0


def test_prompt_prints_the_three_messages(dataset_dir, capsys):
    frame = load_dataset(dataset_dir).frames[4]
    example = build_chat(frame, PromptEncoder())
    code, stdout, _ = _run(capsys, "prompt", dataset_dir, "--token", frame.token)
    assert code == 0
    for role, text in (("system", example.system), ("user", example.user), ("assistant", example.assistant)):
        assert f"===== {role} ({frame.token}) =====\n{text}\n" in stdout
    by_index = _run(capsys, "prompt", dataset_dir, "--index", 4)[1]
    assert by_index == stdout


def test_prompt_shows_the_motion_hint_when_asked(dataset_dir, capsys):
    frame = load_dataset(dataset_dir).frames[4]
    example = build_chat(frame, PromptEncoder(PromptConfig(motion_hint=True)))
    stdout = _run(capsys, "prompt", dataset_dir, "--token", frame.token, "--motion-hint")[1]
    assert "Constant-Velocity Rollout" in example.user
    for role, text in (("system", example.system), ("user", example.user), ("assistant", example.assistant)):
        assert f"===== {role} ({frame.token}) =====\n{text}\n" in stdout
    assert "Constant-Velocity Rollout" not in _run(capsys, "prompt", dataset_dir, "--token", frame.token)[1]


@pytest.mark.parametrize("command", ["export", "prompt", "tokens"])
@pytest.mark.parametrize("retired", [["--acceleration-hint"], ["--answer-offsets"], ["--decimals", "1"]])
def test_retired_prompt_options_are_usage_errors(dataset_dir, tmp_path, capsys, command, retired):
    which = ["--out", tmp_path / "x.jsonl"] if command == "export" else ["--index", 0]
    code, _, stderr = _run(capsys, command, dataset_dir, *which, *retired)
    assert code == 2 and "No such option" in stderr
    assert not (tmp_path / "x.jsonl").exists()


def test_prompt_of_a_frame_without_target_still_shows_the_prompt(dataset_dir, capsys):
    code, stdout, _ = _run(capsys, "prompt", dataset_dir, "--token", INCOMPLETE_TOKEN)
    assert code == 0
    assert "Mission Goal:" in stdout and "(no target: the human future is incomplete" in stdout


@pytest.mark.parametrize(
    "command, extra, message",
    [
        ("prompt", ["--index", "99"], "index 99 out of range"),
        ("prompt", ["--index", "-1"], "index -1 out of range"),
        ("prompt", ["--token", "nope"], "no frame with token 'nope'"),
        ("prompt", [], "exactly one of --index or --token"),
        ("prompt", ["--index", "0", "--split", "nope"], "no split 'nope'"),
        ("tokens", ["--index", "99"], "index 99 out of range"),
        ("tokens", ["--token", "nope"], "no frame with token 'nope'"),
        ("tokens", ["--index", "0", "--tokenizer", "/nonexistent/tok"], "neither 'cl100k' nor"),
    ],
)
def test_inspection_errors_are_one_line(dataset_dir, capsys, command, extra, message):
    code, _, stderr = _run(capsys, command, dataset_dir, *extra)
    assert code == 1
    assert message in stderr and "Traceback" not in stderr
    assert len(stderr.strip().splitlines()) == 1


def test_missing_dataset_is_one_line(tmp_path, capsys):
    code, _, stderr = _run(capsys, "prompt", tmp_path / "nothing", "--index", 0)
    assert code == 1 and "no such dataset directory" in stderr


def test_cl100k_splits_coordinates_into_metres_and_centimetres():
    tokenizer = load_tokenizer("cl100k")
    assert coordinate_pieces(tokenizer, "[(0.50,23.17)]") == [("0.50", ["0", ".", "50"]), ("23.17", ["23", ".", "17"])]


def test_section_counts_add_up_to_each_message(dataset_dir):
    tokenizer = load_tokenizer("cl100k")
    example = build_chat(load_dataset(dataset_dir).frames[0], PromptEncoder())
    counts = section_token_counts(tokenizer, example)
    assert [(c.role, c.section) for c in counts] == [
        ("system", "system"),
        ("user", "Perception and Prediction"),
        ("user", "Ego-States"),
        ("user", "Historical Trajectory (last 2 seconds)"),
        ("user", "Mission Goal"),
        ("assistant", "Thoughts"),
        ("assistant", "Meta Action"),
        ("assistant", "Trajectory"),
    ]
    for role, text in (("system", example.system), ("user", example.user), ("assistant", example.assistant)):
        assert sum(c.tokens for c in counts if c.role == role) == len(tokenizer.encode(text))
        assert sum(c.characters for c in counts if c.role == role) == len(text)


def test_tokens_command_with_cl100k(dataset_dir, capsys):
    code, stdout, _ = _run(capsys, "tokens", dataset_dir, "--index", 0, "--pieces")
    assert code == 0
    assert "tokens per section" in stdout
    assert '"0" "." "00"' in stdout  # the lateral 0.00 of a straight trajectory
    assert "===== assistant, cut into tokens =====" in stdout
    assert "|.|" in stdout


def test_tokens_command_with_a_hugging_face_tokenizer(dataset_dir, tmp_path, capsys):
    from tokenizers import Tokenizer, models, pre_tokenizers, trainers

    # A tiny word-level-ish BPE trained on prompts, saved as save_pretrained would.
    tokenizer = Tokenizer(models.BPE(unk_token="[UNK]"))
    tokenizer.pre_tokenizer = pre_tokenizers.Sequence(
        [pre_tokenizers.Whitespace(), pre_tokenizers.Digits(individual_digits=True)]
    )
    example = build_chat(load_dataset(dataset_dir).frames[0], PromptEncoder())
    trainer = trainers.BpeTrainer(vocab_size=200, special_tokens=["[UNK]"])
    tokenizer.train_from_iterator([example.system, example.user, example.assistant], trainer=trainer)
    directory = tmp_path / "tiny-tokenizer"
    directory.mkdir()
    tokenizer.save(str(directory / "tokenizer.json"))

    code, stdout, _ = _run(capsys, "tokens", dataset_dir, "--index", 0, "--tokenizer", directory)
    assert code == 0
    assert str(directory) in stdout.replace("\n", "")
    # Digits one by one: the last waypoint of scene 0 (6 m/s for 3 s) is 18.00.
    assert '18.00 -> "1" "8" "." "0" "0"' in stdout

    loaded = load_tokenizer(str(directory))
    counts = section_token_counts(loaded, example)
    assert sum(c.tokens for c in counts if c.role == "user") == len(loaded.encode(example.user))


def test_corrupt_tokenizer_file_is_a_clear_error(dataset_dir, tmp_path, capsys):
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "tokenizer.json").write_text("{not json")
    code, _, stderr = _run(capsys, "tokens", dataset_dir, "--index", 0, "--tokenizer", bad)
    assert code == 1 and "not a readable Hugging Face tokenizer" in stderr
    empty = tmp_path / "empty"
    empty.mkdir()
    code, _, stderr = _run(capsys, "tokens", dataset_dir, "--index", 0, "--tokenizer", empty)
    assert code == 1 and "no tokenizer.json" in stderr


def test_info_counts_meta_actions(dataset_dir, capsys):
    code, stdout, _ = _run(capsys, "info", dataset_dir, "--json")
    assert code == 0
    meta_actions = json.loads(stdout)["meta_actions"]
    assert meta_actions == {
        "MOVE FORWARD WITH A CONSTANT SPEED": N_SCENES * FRAMES_PER_SCENE - 1,
        "(incomplete future)": 1,
    }


def test_prompt_and_tokens_with_the_memory_section(dataset_dir, capsys):
    from gptdriver.dataset import load_dataset
    from gptdriver.language.lookup import pick_frame
    from gptdriver.language.prompts import MEMORY_LINE
    from gptdriver.planners.memory import ExperienceMemory

    dataset = load_dataset(dataset_dir)
    frame = pick_frame(dataset, index=0, split="val")
    memory = ExperienceMemory.build(dataset.split("train"))
    future, action = memory.experiences(frame.observation, 1)[0]
    code, stdout, _ = _run(capsys, "prompt", dataset_dir, "--index", 0, "--split", "val", "--memory", 1)
    assert code == 0
    lines = [line for line in stdout.splitlines() if line.startswith(MEMORY_LINE)]
    assert lines == [f"{MEMORY_LINE} [{', '.join(f'({x:.2f},{y:.2f})' for x, y in future)}] ({action})"]
    code, stdout, _ = _run(capsys, "tokens", dataset_dir, "--index", 0, "--split", "val", "--memory", 2)
    assert code == 0 and "│ Experience Memory " in stdout  # a row of its own in the section table
    code, _, stderr = _run(capsys, "prompt", dataset_dir, "--index", 0, "--memory", -1)
    assert code != 0 and "--memory" in stderr and "greater than or equal to 0" in stderr
