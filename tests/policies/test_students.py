"""Student / DDM training on small synthetic datasets: the losses that are claimed are the ones optimised."""

import numpy as np
import pytest
import torch
from skydodge.policies.networks import TeacherPolicy
from skydodge.policies.students import StudentTrainConfig, load_history_model, train_history_model


def _dataset(path, teacher: TeacherPolicy, n_eps: int = 40, steps: int = 25, seed: int = 0):
    """z is a fixed linear map of the embedding; the action is the teacher's head on (s, z), clipped."""
    rng = np.random.default_rng(seed)
    n = n_eps * steps
    state = rng.normal(0, 1, (n, 13)).astype(np.float32)
    emb = rng.normal(0, 1, (n, 128)).astype(np.float32)
    w = np.random.default_rng(1).normal(0, 0.08, (128, 8)).astype(np.float32)
    z = np.tanh(emb @ w).astype(np.float32)
    with torch.no_grad():
        action = teacher.head(torch.from_numpy(state), torch.from_numpy(z)).clamp(-1, 1).numpy()
    np.savez(path, state=state, embedding=emb, z=z, action=action, privileged=np.zeros((n, 20), np.float32),
             episode=np.repeat(np.arange(n_eps), steps).astype(np.int32),
             step=np.tile(np.arange(steps), n_eps).astype(np.int32))
    return path


@pytest.fixture(scope="module")
def teacher() -> TeacherPolicy:
    torch.manual_seed(0)
    return TeacherPolicy().eval()


def test_ddm_action_loss_needs_the_teacher(tmp_path, teacher):
    data = _dataset(tmp_path / "d.npz", teacher)
    with pytest.raises(ValueError, match="needs the teacher"):
        train_history_model([data], tmp_path / "m.pt", StudentTrainConfig(kind="ddm", epochs=1), progress=False)


@pytest.mark.parametrize("action_weight", [0.0, 1.0])
def test_ddm_training_lowers_its_validation_losses(tmp_path, teacher, action_weight):
    data = _dataset(tmp_path / "d.npz", teacher)
    cfg = StudentTrainConfig(kind="ddm", history=4, epochs=12, batch_size=32, lr=2e-3, val_fraction=0.2,
                             action_weight=action_weight)
    res = train_history_model([data], tmp_path / "m.pt", cfg, progress=False,
                              teacher=teacher if action_weight else None)
    first, last = res["history"][0], res["history"][-1]
    assert last["val_mse"] < 0.8 * first["val_mse"]
    if action_weight:
        assert last["val_action_mse"] < first["val_action_mse"]
    else:
        assert "val_action_mse" not in last
    model, blob = load_history_model(tmp_path / "m.pt")
    assert blob["model"]["history"] == 4 and model.history == 4


def test_a_ddm_ships_the_head_it_was_trained_through(tmp_path, teacher):
    from skydodge.policies.networks import build_exportable

    data = _dataset(tmp_path / "d.npz", teacher, n_eps=8)
    cfg = StudentTrainConfig(kind="ddm", history=4, epochs=1, batch_size=32)
    train_history_model([data], tmp_path / "m.pt", cfg, progress=False, teacher=teacher)
    _, blob = load_history_model(tmp_path / "m.pt")
    head = build_exportable("ddm-head", blob)
    s, z = torch.randn(5, 13), torch.randn(5, 8)
    with torch.no_grad():
        torch.testing.assert_close(head(s, z), teacher.head(s, z), rtol=0, atol=0)
    train_history_model([data], tmp_path / "n.pt", cfg.model_copy(update={"action_weight": 0.0}), progress=False)
    _, bare = load_history_model(tmp_path / "n.pt")
    with pytest.raises(ValueError, match="no teacher head"):
        build_exportable("ddm-head", bare)


def test_a_student_can_start_from_the_ddms_encoder_but_not_from_another_architecture(tmp_path, teacher):
    data = _dataset(tmp_path / "d.npz", teacher, n_eps=8)
    ddm_cfg = StudentTrainConfig(kind="ddm", history=4, epochs=1, batch_size=32, action_weight=0.0)
    train_history_model([data], tmp_path / "ddm.pt", ddm_cfg, progress=False)
    ddm, _ = load_history_model(tmp_path / "ddm.pt")
    # lr 0: the copied encoder must come out of training exactly as it went in; the head is fresh
    st_cfg = StudentTrainConfig(kind="student-transformer", history=4, epochs=1, batch_size=32, lr=1e-12,
                                weight_decay=0.0)
    res = train_history_model([data], tmp_path / "st.pt", st_cfg, progress=False, init_encoder=tmp_path / "ddm.pt")
    assert res["init_encoder"] == str(tmp_path / "ddm.pt")
    student, blob = load_history_model(tmp_path / "st.pt")
    for k, v in ddm.state_dict().items():
        if k.startswith("encoder."):
            torch.testing.assert_close(student.state_dict()[k], v, rtol=0, atol=1e-9)
    assert student.head[-1].out_features == 4 and blob["kind"] == "student-transformer"
    with pytest.raises(ValueError, match="does not fit"):
        train_history_model([data], tmp_path / "tcn.pt", st_cfg.model_copy(update={"kind": "student-tcn"}),
                            progress=False, init_encoder=tmp_path / "ddm.pt")
    with pytest.raises(ValueError, match="does not fit"):
        train_history_model([data], tmp_path / "h6.pt", st_cfg.model_copy(update={"history": 6}),
                            progress=False, init_encoder=tmp_path / "ddm.pt")
    with pytest.raises(ValueError, match="not both"):
        train_history_model([data], tmp_path / "x.pt", st_cfg, progress=False, init=tmp_path / "st.pt",
                            init_encoder=tmp_path / "ddm.pt")


def test_a_fine_tune_keeps_the_architecture_of_the_model_it_starts_from(tmp_path, teacher):
    # DAgger fine-tunes a student with a default config: a TCN with the newest-step readout and a
    # 6-step history must come out as one, not fail on the head's shape or silently change.
    data = _dataset(tmp_path / "d.npz", teacher, n_eps=8)
    cfg = StudentTrainConfig(kind="student-tcn", history=6, readout="last+mean", epochs=1, batch_size=32)
    train_history_model([data], tmp_path / "a.pt", cfg, progress=False)
    default = StudentTrainConfig(kind="student-tcn", epochs=1, batch_size=32, lr=1e-12, weight_decay=0.0)
    train_history_model([data], tmp_path / "b.pt", default, init=tmp_path / "a.pt", progress=False)
    (a, blob_a), (b, blob_b) = load_history_model(tmp_path / "a.pt"), load_history_model(tmp_path / "b.pt")
    assert blob_b["model"] == blob_a["model"]
    assert b.readout == "last+mean" and b.history == 6
    x = torch.randn(3, 6, 141)
    with torch.no_grad():
        torch.testing.assert_close(b(x), a(x), rtol=1e-5, atol=1e-5)  # lr ~0: the same weights


def test_a_ddm_fine_tune_through_another_teachers_head_is_refused(tmp_path, teacher):
    # The DDMP flies the head its DDM ships; labels and head of another teacher would not match it.
    data = _dataset(tmp_path / "d.npz", teacher, n_eps=8)
    cfg = StudentTrainConfig(kind="ddm", layers=1, epochs=1, batch_size=32)
    train_history_model([data], tmp_path / "a.pt", cfg, progress=False, teacher=teacher)
    torch.manual_seed(1)
    other = TeacherPolicy().eval()
    with pytest.raises(ValueError, match="another policy head"):
        train_history_model([data], tmp_path / "b.pt", cfg, progress=False, teacher=other, init=tmp_path / "a.pt")
    train_history_model([data], tmp_path / "b.pt", cfg, progress=False, teacher=teacher, init=tmp_path / "a.pt")
    assert (tmp_path / "b.pt").is_file()


def test_a_transformer_fine_tune_can_extend_its_history_from_its_oldest_position(tmp_path, teacher):
    # init_history=extend: a 6-step student goes on as a 10-step one; the newest 6 positions keep
    # their weights, the 4 older steps start at the oldest. Fed 6 steps it is still the model it
    # started from (lr ~0); a TCN or a shorter history is refused.
    data = _dataset(tmp_path / "d.npz", teacher, n_eps=8)
    cfg = StudentTrainConfig(kind="student-transformer", history=6, layers=1, epochs=1, batch_size=32)
    train_history_model([data], tmp_path / "a.pt", cfg, progress=False)
    longer = cfg.model_copy(update={"history": 10, "init_history": "extend", "lr": 1e-12, "weight_decay": 0.0})
    train_history_model([data], tmp_path / "b.pt", longer, init=tmp_path / "a.pt", progress=False)
    (a, _), (b, _) = load_history_model(tmp_path / "a.pt"), load_history_model(tmp_path / "b.pt")
    assert b.history == 10 and b.encoder.pos.shape[1] == 10
    torch.testing.assert_close(b.encoder.pos[:, 4:], a.encoder.pos, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(b.encoder.pos[:, :4], a.encoder.pos[:, :1].expand(-1, 4, -1), rtol=1e-5, atol=1e-6)
    x = torch.randn(3, 6, 141)
    with torch.no_grad():
        torch.testing.assert_close(b(x), a(x), rtol=1e-4, atol=1e-5)
    with pytest.raises(ValueError, match="lengthens"):
        train_history_model([data], tmp_path / "c.pt", longer.model_copy(update={"history": 4}),
                            init=tmp_path / "a.pt", progress=False)
    tcn = StudentTrainConfig(kind="student-tcn", history=6, epochs=1, batch_size=32)
    train_history_model([data], tmp_path / "t.pt", tcn, progress=False)
    with pytest.raises(ValueError, match="lengthens"):
        train_history_model([data], tmp_path / "c.pt", tcn.model_copy(update={"init_history": "extend"}),
                            init=tmp_path / "t.pt", progress=False)


def test_a_smaller_ddm_distilled_from_a_trained_one_learns_its_outputs_and_flies_its_head(tmp_path, teacher):
    from skydodge.policies.networks import build_exportable
    from skydodge.policies.students import distilled_targets, features, load_policy_data
    from skydodge.skywire.history import history_indices

    data = _dataset(tmp_path / "d.npz", teacher)
    src_cfg = StudentTrainConfig(kind="ddm", history=4, epochs=2, batch_size=32, lr=2e-3)
    train_history_model([data], tmp_path / "src.pt", src_cfg, progress=False, teacher=teacher)
    source, src_blob = load_history_model(tmp_path / "src.pt")
    # The targets are the source's own outputs on each step's history.
    d = load_policy_data([data])
    feats = torch.from_numpy(features(d))
    with torch.no_grad():
        want = source(feats[torch.from_numpy(history_indices(d["episode"], 4))])
    torch.testing.assert_close(distilled_targets(src_blob, feats, d["episode"]), want, rtol=0, atol=0)

    cfg = StudentTrainConfig(kind="ddm", history=4, layers=2, epochs=12, batch_size=32, lr=2e-3, val_fraction=0.2)
    res = train_history_model([data], tmp_path / "small.pt", cfg, progress=False, distill_from=tmp_path / "src.pt")
    assert res["distilled_from"] == str(tmp_path / "src.pt")
    assert res["history"][-1]["val_mse"] < 0.5 * res["history"][0]["val_mse"]
    small, blob = load_history_model(tmp_path / "small.pt")
    assert blob["model"]["layers"] == 2 and len(small.encoder.blocks) == 2 and len(source.encoder.blocks) == 6
    # No teacher given: the distilled DDM ships (and was trained through) the head its source flies.
    s, z = torch.randn(5, 13), torch.randn(5, 8)
    with torch.no_grad():
        torch.testing.assert_close(build_exportable("ddm-head", blob)(s, z),
                                   build_exportable("ddm-head", src_blob)(s, z), rtol=0, atol=0)
    other = TeacherPolicy().eval()  # another head: refused
    with pytest.raises(ValueError, match="not the one"):
        train_history_model([data], tmp_path / "x.pt", cfg, progress=False, teacher=other,
                            distill_from=tmp_path / "src.pt")
    with pytest.raises(ValueError, match="cannot distil"):
        train_history_model([data], tmp_path / "x.pt", cfg.model_copy(update={"kind": "student-transformer"}),
                            progress=False, distill_from=tmp_path / "src.pt")
    with pytest.raises(ValueError, match="layers"):
        train_history_model([data], tmp_path / "x.pt", cfg.model_copy(update={"kind": "student-tcn"}),
                            progress=False)


def test_a_shallower_model_starts_from_evenly_spaced_blocks_of_its_source():
    from skydodge.policies.networks import HistoryModel
    from skydodge.policies.students import start_from_blocks

    torch.manual_seed(0)
    src = HistoryModel("transformer", 8, 4, layers=6)
    blob = {"model": src.spec(), "state_dict": src.state_dict()}
    same = HistoryModel("transformer", 8, 4, layers=6)
    assert start_from_blocks(same, blob) == [0, 1, 2, 3, 4, 5]
    x = torch.randn(3, 4, 141)
    with torch.no_grad():
        torch.testing.assert_close(same(x), src(x), rtol=0, atol=0)
    small = HistoryModel("transformer", 8, 4, layers=3)
    assert start_from_blocks(small, blob) == [0, 2, 5]  # first and last kept
    for mine, theirs in zip(small.encoder.blocks, (src.encoder.blocks[i] for i in (0, 2, 5))):
        for a, b in zip(mine.state_dict().values(), theirs.state_dict().values()):
            assert torch.equal(a, b)
    assert torch.equal(small.head[0].weight, src.head[0].weight) and torch.equal(small.encoder.pos, src.encoder.pos)
    with pytest.raises(ValueError, match="cannot start"):
        start_from_blocks(HistoryModel("transformer", 8, 6, layers=3), blob)  # another history length
    with pytest.raises(ValueError, match="cannot start"):
        start_from_blocks(HistoryModel("transformer", 8, 4, layers=8), blob)  # deeper than the source


def test_a_ddm_distilled_across_detectors_learns_the_sources_outputs_on_the_sources_embedding(tmp_path, teacher):
    from skydodge.policies.students import distilled_targets, features, load_policy_data

    # The same steps embedded by two "detectors": B's embedding is A's with its channels permuted.
    a = dict(np.load(_dataset(tmp_path / "a.npz", teacher)))
    perm = np.random.default_rng(3).permutation(128)
    np.savez(tmp_path / "a.npz", **a, detector=np.array("det-a"))
    np.savez(tmp_path / "b.npz", **(a | {"embedding": a["embedding"][:, perm]}), detector=np.array("det-b"))
    src_cfg = StudentTrainConfig(kind="ddm", history=4, epochs=4, batch_size=32, lr=2e-3)
    train_history_model([tmp_path / "a.npz"], tmp_path / "src.pt", src_cfg, progress=False, teacher=teacher)
    cfg = StudentTrainConfig(kind="ddm", history=4, layers=2, epochs=12, batch_size=32, lr=2e-3, val_fraction=0.2)
    with pytest.raises(ValueError, match="det-a"):  # the source does not read B's embedding
        train_history_model([tmp_path / "b.npz"], tmp_path / "x.pt", cfg, progress=False,
                            distill_from=tmp_path / "src.pt")
    res = train_history_model([tmp_path / "b.npz"], tmp_path / "x.pt", cfg, progress=False,
                              distill_from=tmp_path / "src.pt", source_data=[tmp_path / "a.npz"])
    assert res["detector"] == "det-b" and res["source_data"] == [str(tmp_path / "a.npz")]
    model, blob = load_history_model(tmp_path / "x.pt")
    assert blob["detector"] == "det-b"
    da, db = load_policy_data([tmp_path / "a.npz"]), load_policy_data([tmp_path / "b.npz"])
    src_blob = torch.load(tmp_path / "src.pt", weights_only=True)
    on_a = distilled_targets(src_blob, torch.from_numpy(features(da)), da["episode"])  # what it should learn
    on_b = distilled_targets(src_blob, torch.from_numpy(features(db)), db["episode"])  # the source misread
    learned = distilled_targets(blob, torch.from_numpy(features(db)), db["episode"])
    assert float(((learned - on_a) ** 2).mean()) < 0.25 * float(((on_b - on_a) ** 2).mean())
    # Source data that are not the data's steps, or not the source's embedding, are refused.
    np.savez(tmp_path / "c.npz", **(a | {"state": a["state"] + 1.0}), detector=np.array("det-a"))
    with pytest.raises(ValueError, match="not the data's steps"):
        train_history_model([tmp_path / "b.npz"], tmp_path / "x.pt", cfg, progress=False,
                            distill_from=tmp_path / "src.pt", source_data=[tmp_path / "c.npz"])
    with pytest.raises(ValueError, match="det-"):
        train_history_model([tmp_path / "b.npz"], tmp_path / "x.pt", cfg, progress=False,
                            distill_from=tmp_path / "src.pt", source_data=[tmp_path / "b.npz"])
    with pytest.raises(ValueError, match="give distill_from"):
        train_history_model([tmp_path / "b.npz"], tmp_path / "x.pt", cfg, progress=False, teacher=teacher,
                            source_data=[tmp_path / "a.npz"])
    # The start may be the source itself (it reads the source's embedding): a fine-tune onto B from A's model.
    ft = StudentTrainConfig(kind="ddm", history=4, epochs=1, batch_size=32, lr=2e-3)
    res = train_history_model([tmp_path / "b.npz"], tmp_path / "y.pt", ft, progress=False, init=tmp_path / "src.pt",
                              distill_from=tmp_path / "src.pt", source_data=[tmp_path / "a.npz"])
    assert res["detector"] == "det-b"
    with pytest.raises(ValueError, match="det-"):  # without the source's own embedding, A's start is refused on B
        train_history_model([tmp_path / "b.npz"], tmp_path / "y.pt", ft, progress=False, init=tmp_path / "src.pt",
                            teacher=teacher)


def test_a_history_model_keeps_its_teachers_action_space_through_fine_tunes(tmp_path, teacher):
    """The labels' teacher's world ships with the model (a CTBR teacher's DDM commands CTBR), and a fine-tune
    from it keeps it; without one the file has none (rotors, as before CTBR)."""
    data = _dataset(tmp_path / "d.npz", teacher, n_eps=8)
    cfg = StudentTrainConfig(kind="ddm", history=4, epochs=1, batch_size=32)
    train_history_model([data], tmp_path / "a.pt", cfg, progress=False, teacher=teacher, world={"action": "ctbr"})
    train_history_model([data], tmp_path / "b.pt", cfg, progress=False, teacher=teacher, init=tmp_path / "a.pt")
    train_history_model([data], tmp_path / "c.pt", cfg, progress=False, teacher=teacher)
    worlds = [load_history_model(tmp_path / f"{n}.pt")[1].get("world") for n in "abc"]
    assert worlds == [{"action": "ctbr"}, {"action": "ctbr"}, None]
