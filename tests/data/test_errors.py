from pandora_data.errors import choices_hint


def test_a_short_list_of_choices_is_named_whole() -> None:
    assert choices_hint("nope", ["b", "a"]) == "songs are: a, b"


def test_a_long_list_names_its_size_and_the_closest_few_first() -> None:
    ids = [f"bach-bwv{n}" for n in range(100, 450)]
    hint = choices_hint("bach-bwv2690", ids)
    assert hint.startswith("350 songs, the closest: ")
    named = hint.split(": ", 1)[1].split(", ")
    assert len(named) == 5 and "bach-bwv269" in named
    assert "bach-bwv100" not in named
