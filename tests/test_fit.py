"""Skeleton refinement (fit.py): exact bone lengths, recovery of known poses, robustness to the
initialisation, gradients through the solve against finite differences, one compilation per
sequence, vmap against per-frame fits.

Known answers: graphs are sampled from poses built here with the template's bone lengths, so the
true joints are known exactly. The template is a hand-made adult (1.75 m), independent of the
package's ASF code.
"""

import jax
import jax.numpy as jnp
import numpy as np
import optimistix as optx
import pytest
from jaxtyping import TypeCheckError

from jaxskel import fit, fit_common, fit_init, skeleton
from jaxskel.bench import fit as bench_fit
from jaxskel.calib import rodrigues
from jaxskel.errors import InputError
from jaxskel.graph import PaddedGraph, SkeletalGraph
from jaxskel.skeleton import BONES, JOINT_INDEX, JOINTS, LABELLED_JOINTS

# Tolerances of the fit tests.
BONE_LENGTH_TOL = 1e-3  # m: fitted bone lengths vs the template's
POSE_TOL = 0.010  # m per joint: fitted vs true pose
INIT_PERTURBATION = 0.10  # m: largest joint displacement of a perturbed initialisation
# Finite differences in float32 through an iterative solve: the solve is converged to ~1e-6 m, so
# a central difference with a 1 mm step carries ~1e-3 absolute noise on derivatives of order 1.
# A bone sample next to a graph node may switch edges within one step (a kink of the fitted pose),
# so each derivative is the median of central differences with steps of 0.25 to 4 mm. (With the
# arms drawn to their branches off the trunk, FitParams.free_arm_length, two of the three steps
# 0.5, 1 and 2 mm met such a switch on one bone of frame 2: -0.050 and -0.052 against -0.043 from
# the other steps and the analytic gradient.)
FD_STEPS = (2.5e-4, 5e-4, 1e-3, 2e-3, 4e-3)
FD_ATOL = 5e-3
FD_RTOL = 1e-2
# A template 2 % short of the subject: the fit keeps residuals, so the derivatives are not trivial,
# and the bones stay clear of the graph's corners, where the nearest edge switches and the fitted
# pose is not differentiable (with 5 % the finite differences change with the step).
WRONG_SCALE = 0.98
# The paper's fit, without the girdle prior (FitParams.girdle_prior_weight, default 1): the
# synthetic graphs show the whole skeleton, and the known answers are the graphs' poses.
PLAIN = fit.FitParams(girdle_prior_weight=0.0)
TIGHT = fit.FitParams(girdle_prior_weight=0.0, rtol=1e-6, atol=1e-7)

TEMPLATE = bench_fit.adult_template()  # the synthetic adult the fit benchmark also uses


def random_pose(rng, template=TEMPLATE, limb_angle=1.0, torso_angle=0.15):
    """A pose with exactly the template's bone lengths (skeleton.random_pose)."""
    return skeleton.random_pose(rng, template, limb_angle=(0.0, limb_angle), torso_angle=(0.0, torso_angle))


def bone_lengths_of(joints):
    joints = np.asarray(joints, np.float64)
    return np.array([np.linalg.norm(joints[c] - joints[p]) for p, c in BONES])


def joint_errors(a, b):
    return np.linalg.norm(np.asarray(a, np.float64) - np.asarray(b, np.float64), axis=-1)


def _segment_distance(points, a, b):
    """Brute-force NumPy distance from each point to the nearest segment (independent of fit.py)."""
    ab = b - a
    t = np.clip(np.einsum("pmk,mk->pm", points[:, None] - a[None], ab) / np.maximum((ab * ab).sum(-1), 1e-12), 0, 1)
    closest = a[None] + t[..., None] * ab[None]
    return np.linalg.norm(points[:, None] - closest, axis=-1).min(axis=1)


@pytest.fixture(scope="module")
def frames():
    """Eight known poses, their graphs, labels and graph-aware initialisations."""
    rng = np.random.default_rng(7)
    out = []
    for _ in range(8):
        pose = random_pose(rng)
        sg = fit.sample_graph_from_joints(pose)
        init = fit_init.init_joints_from_labels(sg.labelled, TEMPLATE, sg.graph)
        out.append((pose, sg, np.asarray(init)))
    return out


def test_sampled_graph_is_a_tree_rooted_at_the_head():
    pose = random_pose(np.random.default_rng(0))
    sg = fit.sample_graph_from_joints(pose, spacing=0.03)
    g = sg.graph
    n = int(np.sum(g.mask))
    parent = np.asarray(g.parent)[:n]
    assert parent[0] == -1 and np.all(parent[1:] >= 0) and np.all(parent[1:] < np.arange(1, n))
    pos = np.asarray(g.positions)[:n]
    np.testing.assert_allclose(pos[0], pose[JOINT_INDEX["Head"]], atol=1e-6)
    edges = np.linalg.norm(pos[1:] - pos[parent[1:]], axis=1)
    assert edges.max() <= 0.03 * 1.5 + 1e-6
    np.testing.assert_allclose(sg.labelled, pose[[JOINT_INDEX[j] for j in LABELLED_JOINTS]], atol=1e-6)
    assert g.positions.dtype == jnp.float32 and g.parent.dtype == jnp.int32
    assert g.mask.dtype == jnp.bool_ and g.radius.dtype == jnp.float32


def test_known_poses_are_recovered_with_exact_bone_lengths(frames):
    for pose, sg, init in frames:
        res = fit.fit_skeleton(sg.graph, TEMPLATE, init, sg.labelled, params=PLAIN)
        assert int(res.result) == 0, fit.result_message(res.result)
        np.testing.assert_allclose(bone_lengths_of(res.joints), TEMPLATE.bone_lengths, atol=BONE_LENGTH_TOL)
        assert joint_errors(res.joints, pose).max() < POSE_TOL
        # graph_rms against a brute-force distance of the fitted bones to every edge.
        g = sg.graph
        n = int(np.sum(g.mask))
        pos = np.asarray(g.positions, np.float64)[:n]
        par = np.asarray(g.parent)[:n]
        a, b = pos[1:], pos[par[1:]]
        j = np.asarray(res.joints, np.float64)
        k = fit.FitParams().samples_per_bone
        t = (np.arange(k) + 0.5) / k
        samples = np.concatenate([j[p] + t[:, None] * (j[c] - j[p]) for p, c in BONES])
        rms = np.sqrt(np.mean(_segment_distance(samples, a, b) ** 2))
        assert abs(float(res.graph_rms) - rms) < 1e-4
        assert rms < 2e-3


def test_perturbed_initialisation_converges_to_the_same_pose(frames):
    rng = np.random.default_rng(11)
    lengths = TEMPLATE.bone_lengths
    for pose, sg, _ in frames:
        # Turn every bone and shift the pelvis (bone lengths kept), scaled down until the largest
        # joint displacement is at most 10 cm.
        turns = rng.normal(size=(len(BONES), 3)) * 0.3
        shift = rng.normal(size=3) * 0.03

        def perturbed(scale):
            j = np.zeros_like(pose)
            j[JOINT_INDEX["Pelvis"]] = pose[JOINT_INDEX["Pelvis"]] + scale * shift
            for b, (p, c) in enumerate(BONES):
                j[c] = j[p] + rodrigues(scale * turns[b]) @ (pose[c] - pose[p])
            return j

        scale = 1.0
        while joint_errors(perturbed(scale), pose).max() > INIT_PERTURBATION:
            scale *= 0.95
        init = perturbed(scale)
        assert joint_errors(init, pose).max() > 0.05  # a real perturbation
        np.testing.assert_allclose(bone_lengths_of(init), lengths, atol=1e-9)
        res = fit.fit_skeleton(sg.graph, TEMPLATE, init, sg.labelled, params=PLAIN)
        assert int(res.result) == 0
        np.testing.assert_allclose(bone_lengths_of(res.joints), lengths, atol=BONE_LENGTH_TOL)
        assert joint_errors(res.joints, pose).max() < POSE_TOL


def test_initialisation_from_labels(frames):
    for pose, sg, init in frames:
        np.testing.assert_allclose(bone_lengths_of(init), TEMPLATE.bone_lengths, atol=1e-5)
        assert joint_errors(init[JOINT_INDEX["Pelvis"]], pose[JOINT_INDEX["Pelvis"]]) < 1e-5
        for root, mid, end in (
            ("ShoulderL", "ElbowL", "HandL"),
            ("ShoulderR", "ElbowR", "HandR"),
            ("HipL", "KneeL", "FootL"),
            ("HipR", "KneeR", "FootR"),
        ):
            # Two-bone IK: the end joint is on its label when the label is within reach of the
            # initial root joint, else it points at it at full stretch.
            r, m, e = (JOINT_INDEX[j] for j in (root, mid, end))
            reach = np.linalg.norm(init[m] - init[r]) + np.linalg.norm(init[e] - init[m])
            gap = np.linalg.norm(sg.labelled[LABELLED_JOINTS.index(end)] - init[r])
            expected = max(gap - reach, 0.0)
            assert abs(joint_errors(init[e], sg.labelled[LABELLED_JOINTS.index(end)]) - expected) < 1e-3, end
        # Without the graph the bends are the template's: still exact lengths, still on the labels.
        plain = np.asarray(fit_init.init_joints_from_labels(sg.labelled, TEMPLATE))
        np.testing.assert_allclose(bone_lengths_of(plain), TEMPLATE.bone_lengths, atol=1e-5)
        assert joint_errors(plain[JOINT_INDEX["Pelvis"]], pose[JOINT_INDEX["Pelvis"]]) < 1e-5
    # The graph-aware bends put elbows and knees near the truth more often than not.
    elbows = [JOINT_INDEX[j] for j in ("ElbowL", "ElbowR", "KneeL", "KneeR")]
    errs = np.concatenate([joint_errors(init[elbows], pose[elbows]) for pose, _, init in frames])
    assert np.median(errs) < 0.06


def test_left_axis_sets_the_initial_torso():
    """Given the body's left (as match's legs' hinges give it), the initial shoulders and hips take
    their sides from it, not from the hands' and feet's differences; the opposite axis swaps them."""
    rng = np.random.default_rng(5)
    girdle = [JOINT_INDEX[j] for j in ("ShoulderL", "ShoulderR", "HipL", "HipR")]
    for _ in range(6):
        pose = random_pose(rng)
        sg = fit.sample_graph_from_joints(pose, noise=0.0, seed=1)
        left = pose[JOINT_INDEX["HipL"]] - pose[JOINT_INDEX["HipR"]]
        left = (left / np.linalg.norm(left)).astype(np.float32)
        for graph in (None, sg.graph):
            init = np.asarray(fit_init.init_joints_from_labels(sg.labelled, TEMPLATE, graph, left_axis=left))
            np.testing.assert_allclose(bone_lengths_of(init), TEMPLATE.bone_lengths, atol=1e-5)
            assert joint_errors(init[girdle], pose[girdle]).max() < 0.06  # torso turned <= 0.15 rad
            flipped = np.asarray(fit_init.init_joints_from_labels(sg.labelled, TEMPLATE, graph, left_axis=-left))
            assert joint_errors(flipped[girdle], pose[girdle]).min() > 0.1


@pytest.mark.slow
def test_fit_from_labels_is_the_initialisation_then_the_fit(frames):
    # The pipeline's one compiled call must give what its two public steps give, and the known pose.
    pose, sg, _ = frames[0]
    mask = np.array([True] * 6 + [False])  # the pelvis label missing
    left = (pose[JOINT_INDEX["HipL"]] - pose[JOINT_INDEX["HipR"]]).astype(np.float32)
    init, res = fit.fit_from_labels(sg.graph, TEMPLATE, sg.labelled, mask, PLAIN, left_axis=left)
    init2 = fit_init.init_joints_from_labels(sg.labelled, TEMPLATE, sg.graph, mask, left_axis=left)
    res2 = fit.fit_skeleton(sg.graph, TEMPLATE, init2, sg.labelled, mask, PLAIN)
    np.testing.assert_allclose(init, init2, atol=1e-6)
    np.testing.assert_allclose(res.joints, res2.joints, atol=1e-5)
    assert int(res.result) == 0 and joint_errors(res.joints, pose).max() < POSE_TOL
    # Under the tests' type checker the annotations fire first; without it, fit.py's own checks.
    with pytest.raises((InputError, TypeCheckError), match="template"):
        fit.fit_from_labels(sg.graph, TEMPLATE.bone_lengths, sg.labelled)
    with pytest.raises((InputError, TypeCheckError), match="labelled"):
        fit.fit_from_labels(sg.graph, TEMPLATE, np.zeros((5, 3), np.float32))


def test_missing_labels_and_no_graph_do_not_fail(frames):
    pose, sg, init = frames[0]
    mask = np.ones(7, bool)
    mask[LABELLED_JOINTS.index("HandL")] = False
    labelled = sg.labelled.copy()
    labelled[LABELLED_JOINTS.index("HandL")] = np.nan  # an unknown label must not leak NaNs
    init2 = fit_init.init_joints_from_labels(labelled, TEMPLATE, sg.graph, mask)
    assert np.all(np.isfinite(init2))
    res = fit.fit_skeleton(sg.graph, TEMPLATE, init2, labelled, mask, PLAIN)
    assert np.all(np.isfinite(res.joints))
    np.testing.assert_allclose(bone_lengths_of(res.joints), TEMPLATE.bone_lengths, atol=BONE_LENGTH_TOL)
    # The graph alone still places the unlabelled hand's arm.
    assert joint_errors(res.joints, pose).max() < 0.05
    empty = sg.graph._replace(mask=jnp.zeros_like(sg.graph.mask))
    res = fit.fit_skeleton(empty, TEMPLATE, init, sg.labelled, params=PLAIN)
    assert np.all(np.isfinite(res.joints))
    np.testing.assert_allclose(bone_lengths_of(res.joints), TEMPLATE.bone_lengths, atol=BONE_LENGTH_TOL)


def test_spurious_branch_does_not_move_the_fit(frames):
    pose, sg, init = frames[1]
    g = sg.graph
    n = int(np.sum(g.mask))
    pos = np.asarray(g.positions).copy()
    parent = np.asarray(g.parent).copy()
    mask = np.asarray(g.mask).copy()
    # A 15 cm stub sticking out of the middle of the spine, sideways and forwards.
    spine_mid = 0.5 * (pose[JOINT_INDEX["Neck"]] + pose[JOINT_INDEX["Pelvis"]])
    attach = int(np.argmin(np.linalg.norm(pos[:n] - spine_mid, axis=1)))
    prev = attach
    for i in range(1, 6):
        pos[n] = pos[attach] + np.array([0.02, -0.03, 0.0]) * i
        parent[n], mask[n], prev = prev, True, n
        n += 1
    noisy = PaddedGraph(jnp.asarray(pos), jnp.asarray(parent), jnp.asarray(mask), g.radius)
    res = fit.fit_skeleton(noisy, TEMPLATE, init, sg.labelled, params=PLAIN)
    assert joint_errors(res.joints, pose).max() < POSE_TOL


def test_noisy_graph_fits_within_a_few_centimetres():
    rng = np.random.default_rng(3)
    for seed in range(3):
        pose = random_pose(rng)
        sg = fit.sample_graph_from_joints(pose, noise=0.01, seed=seed)
        init = fit_init.init_joints_from_labels(sg.labelled, TEMPLATE, sg.graph)
        res = fit.fit_skeleton(sg.graph, TEMPLATE, init, sg.labelled, params=PLAIN)
        np.testing.assert_allclose(bone_lengths_of(res.joints), TEMPLATE.bone_lengths, atol=BONE_LENGTH_TOL)
        assert np.median(joint_errors(res.joints, pose)) < 0.02


def test_second_frame_and_new_weights_do_not_recompile(frames):
    f = fit.fit_joints
    lengths = jnp.asarray(TEMPLATE.bone_lengths, jnp.float32)
    mask = jnp.ones(7, bool)
    (_, sg0, init0), (_, sg1, init1) = frames[:2]
    f(sg0.graph, lengths, init0, sg0.labelled, mask, fit.FitParams())
    size = f._cache_size()
    f(sg1.graph, lengths, init1, sg1.labelled, mask, fit.FitParams())
    f(sg1.graph, lengths * 1.01, init1, sg1.labelled, mask, fit.FitParams(end_weight=3.0, huber_delta=0.1))
    fit.fit_skeleton(sg1.graph, TEMPLATE, init1, sg1.labelled)
    assert f._cache_size() == size


@pytest.mark.slow
def test_vmap_and_batch_agree_with_per_frame_fits(frames):
    # vectorize=True is jax.vmap of the single-frame fit; False loops over frames (lax.map).
    graphs = jax.tree.map(lambda *x: jnp.stack(x), *[sg.graph for _, sg, _ in frames[:4]])
    inits = jnp.stack([init for _, _, init in frames[:4]])
    labelled = jnp.stack([sg.labelled for _, sg, _ in frames[:4]])
    single = [fit.fit_skeleton(sg.graph, TEMPLATE, init, sg.labelled, params=PLAIN) for _, sg, init in frames[:4]]
    for vectorize in (False, True):
        batch = fit.fit_batch(graphs, TEMPLATE, inits, labelled, params=PLAIN, vectorize=vectorize)
        assert batch.joints.shape == (4, 15, 3) and batch.result.shape == (4,)
        for i, res in enumerate(single):
            np.testing.assert_allclose(batch.joints[i], res.joints, atol=1e-4)
            assert int(batch.result[i]) == int(res.result)


def test_result_code_is_kept_per_frame_and_never_raises(frames):
    _, sg, init = frames[0]
    res = fit.fit_skeleton(sg.graph, TEMPLATE, init, sg.labelled, params=fit.FitParams(max_steps=1))
    code = int(res.result)
    assert code == int(optx.RESULTS.nonlinear_max_steps_reached._value)
    assert "maximum number of steps" in fit.result_message(code)
    assert fit.result_message(0) == ""
    assert int(res.n_steps) == 1
    np.testing.assert_allclose(bone_lengths_of(res.joints), TEMPLATE.bone_lengths, atol=BONE_LENGTH_TOL)


@pytest.mark.slow
def test_gradients_through_the_solve_match_finite_differences(frames):
    pose, sg, init = frames[2]
    lengths0 = jnp.asarray(TEMPLATE.bone_lengths * WRONG_SCALE, jnp.float32)
    labelled = jnp.asarray(sg.labelled)
    mask = jnp.ones(7, bool)
    w = jnp.asarray(np.random.default_rng(5).normal(size=(15, 3)), jnp.float32)

    def loss(lengths, positions):
        graph = sg.graph._replace(positions=positions)
        return jnp.sum(w * fit.fit_joints(graph, lengths, init, labelled, mask, TIGHT).joints)

    positions0 = sg.graph.positions
    g_len, g_pos = jax.grad(loss, argnums=(0, 1))(lengths0, positions0)
    assert np.all(np.isfinite(g_len)) and np.all(np.isfinite(g_pos))

    def central(f):
        return float(np.median([(f(h) - f(-h)) / (2 * h) for h in FD_STEPS]))

    # Bone lengths: every component by central differences.
    fd = np.array([central(lambda h, b=b: loss(lengths0.at[b].add(h), positions0)) for b in range(len(BONES))])
    np.testing.assert_allclose(np.asarray(g_len), fd, atol=FD_ATOL, rtol=FD_RTOL)
    # Graph positions: directional derivatives along smooth (affine) deformations of the graph.
    # (Independent random moves of the nodes make every chain jagged, and a bone sample next to a
    # node then switches between its two edges within the finite-difference step.)
    pos = np.asarray(positions0)
    valid = np.asarray(sg.graph.mask)[:, None]
    rng = np.random.default_rng(9)
    for _ in range(3):
        d = jnp.asarray((pos @ rng.normal(size=(3, 3)).T + rng.normal(size=3)) * valid, jnp.float32)
        fd = central(lambda h, d=d: loss(lengths0, positions0 + h * d))
        np.testing.assert_allclose(float(jnp.sum(g_pos * d)), fd, atol=FD_ATOL, rtol=FD_RTOL)


def test_bad_inputs_raise_input_errors(frames):
    _, sg, init = frames[0]
    # Wrong shapes: under the tests' runtime type checker the annotations fire first; without it
    # (users) fit.py's own checks raise InputError naming the argument.
    shape_errors = (InputError, TypeCheckError)
    with pytest.raises(shape_errors, match="init_joints"):
        fit.fit_skeleton(sg.graph, TEMPLATE, init[:14], sg.labelled)
    with pytest.raises(shape_errors, match="labelled"):
        fit.fit_skeleton(sg.graph, TEMPLATE, init, sg.labelled[:, :2])
    with pytest.raises(shape_errors, match="label_mask"):
        fit.fit_skeleton(sg.graph, TEMPLATE, init, sg.labelled, np.ones(7))
    with pytest.raises(shape_errors, match="graph"):
        fit.fit_skeleton(np.zeros((10, 3)), TEMPLATE, init, sg.labelled)
    # What annotations cannot see.
    with pytest.raises(InputError, match="template"):
        fit.fit_skeleton(sg.graph, np.ones(13), init, sg.labelled)
    with pytest.raises(InputError, match="solver"):
        fit.FitParams(solver="newton")
    with pytest.raises(InputError, match="graphs"):
        fit.fit_batch(sg.graph, TEMPLATE, init[None], sg.labelled[None])
    graphs = jax.tree.map(lambda x: jnp.stack([x, x]), sg.graph)
    with pytest.raises(InputError, match="frame counts"):
        fit.fit_batch(graphs, TEMPLATE, init[None], sg.labelled[None])
    with pytest.raises(InputError, match="max_nodes"):
        fit.sample_graph_from_joints(init, max_nodes=10)


def test_builtin_asf_template_fits_its_own_poses():
    from jaxskel.builtin import builtin_skeleton
    from jaxskel.skeleton import template_from_asf

    template = template_from_asf(builtin_skeleton())
    pose = random_pose(np.random.default_rng(2), template)
    sg = fit.sample_graph_from_joints(pose)
    init = fit_init.init_joints_from_labels(sg.labelled, template, sg.graph)
    res = fit.fit_skeleton(sg.graph, template, init, sg.labelled, params=PLAIN)
    np.testing.assert_allclose(bone_lengths_of(res.joints), template.bone_lengths, atol=BONE_LENGTH_TOL)
    assert joint_errors(res.joints, pose).max() < POSE_TOL


def _merged_arms_graph(pose, step=0.03, trunk_radius=0.05):
    """The graph scooping gives for a body whose arms lie against the torso, merged with it in
    the hull: the trunk chain head -> pelvis (scoop radius ``trunk_radius``), the legs, and per arm
    only a stub from the trunk node nearest the hand to the hand (radius 0.05 m). Returns the
    padded graph and the seven labels (at the true joints)."""
    J = skeleton.JOINT_INDEX
    pos, par = [pose[J["Head"]]], [-1]

    def chain(start, a, b):
        n = max(1, int(round(np.linalg.norm(b - a) / step)))
        for i in range(1, n + 1):
            pos.append(a + (b - a) * i / n)
            par.append(start)
            start = len(pos) - 1
        return start

    nodes = {"Head": 0, "Neck": chain(0, pose[J["Head"]], pose[J["Neck"]])}
    nodes["Pelvis"] = chain(nodes["Neck"], pose[J["Neck"]], pose[J["Pelvis"]])
    for s in "LR":
        knee = chain(
            chain(nodes["Pelvis"], pose[J["Pelvis"]], pose[J["Hip" + s]]), pose[J["Hip" + s]], pose[J["Knee" + s]]
        )
        nodes["Foot" + s] = chain(knee, pose[J["Knee" + s]], pose[J["Foot" + s]])
        trunk = np.arange(nodes["Pelvis"] + 1)  # the head-to-pelvis chain comes first
        near = trunk[np.argmin(np.linalg.norm(np.array(pos)[trunk] - pose[J["Hand" + s]], axis=1))]
        nodes["Hand" + s] = chain(int(near), pos[near], pose[J["Hand" + s]])
    radius = np.full(len(pos), 0.05)
    radius[: nodes["Pelvis"] + 1] = trunk_radius
    graph = SkeletalGraph(np.array(pos), np.array(par), radius).to_padded(128)
    return graph, np.array([pos[nodes[j]] for j in skeleton.LABELLED_JOINTS], np.float32)


@pytest.mark.slow
def test_arms_along_the_torso_are_not_folded_onto_the_spine():
    J = skeleton.JOINT_INDEX
    pose = np.asarray(TEMPLATE.rest_positions, np.float64)  # arms hanging at the sides
    graph, labelled = _merged_arms_graph(pose)
    mask = np.ones(7, bool)
    init = np.asarray(fit_init.init_joints_from_labels(labelled, TEMPLATE, graph))
    lengths = jnp.asarray(TEMPLATE.bone_lengths, jnp.float32)
    arms, elbows, shoulders = fit_common.ARM_BONES, [J["ElbowL"], J["ElbowR"]], [J["ShoulderL"], J["ShoulderR"]]
    # Each hand's branch leaves the trunk at the pelvis: 0.26 m off the trunk, under 0.85 x the
    # arm's 0.55 m, so the arm's bones are drawn to no edge; where the graph has the whole arm,
    # they are.
    args, _ = fit._prepare_args(graph, lengths, init, labelled, mask, PLAIN)
    assert np.all(np.asarray(args.bone_w)[arms] == 0) and np.all(np.asarray(args.bone_w)[~arms] > 0)
    whole = fit.sample_graph_from_joints(pose)
    args, _ = fit._prepare_args(whole.graph, lengths, pose, jnp.asarray(whole.labelled), mask, PLAIN)
    assert np.all(np.asarray(args.bone_w) > 0)
    # The labels, the bone lengths and the initialisation then hold the arms at the sides.
    res = fit.fit_skeleton(graph, TEMPLATE, init, labelled, params=PLAIN)
    joints = np.asarray(res.joints)
    assert int(res.result) == 0  # the elbows' hold keeps the solve well posed
    assert np.all(joint_errors(joints[elbows], pose[elbows]) < 0.02)
    assert np.all(joint_errors(joints[shoulders], pose[shoulders]) < 0.02)
    # Drawn to their whole branch (free_arm_length=0), the arms fold onto the spine: the elbows
    # end within 1 cm of the torso's axis (x = 0), 27 cm from the truth.
    folded = np.asarray(
        fit.fit_skeleton(
            graph, TEMPLATE, init, labelled, params=fit.FitParams(girdle_prior_weight=0.0, free_arm_length=0.0)
        ).joints
    )
    assert np.all(np.abs(folded[elbows, 0]) < 0.01) and np.all(joint_errors(folded[elbows], pose[elbows]) > 0.2)


@pytest.mark.parametrize("trunk_radius", [0.12, 0.28])
def test_an_arm_along_the_torso_starts_with_its_elbow_at_the_side_of_the_hull(trunk_radius):
    J = skeleton.JOINT_INDEX
    pose = np.asarray(TEMPLATE.rest_positions, np.float64).copy()
    # fists raised in front of the chest, as in a guard, the arms merged with the torso in the hull:
    # their bends are not in the graph. Scoop radius 0.12 m: a slim torso; 0.28 m: the chest blob
    # that tucked arms make.
    for s, x in (("L", 0.12), ("R", -0.12)):
        pose[J["Hand" + s]] = (x, -0.25, 1.30)
    graph, labelled = _merged_arms_graph(pose, trunk_radius=trunk_radius)
    init = np.asarray(fit_init.init_joints_from_labels(labelled, TEMPLATE, graph))
    lengths = dict(zip(BONES, TEMPLATE.bone_lengths))
    nodes, radius = (
        np.asarray(graph.positions)[np.asarray(graph.mask)],
        np.asarray(graph.radius)[np.asarray(graph.mask)],
    )

    def depth(p):  # how far p lies inside the union of the scoop balls
        return np.max(radius - np.linalg.norm(nodes - p, axis=1))

    for s, side in (("L", 1.0), ("R", -1.0)):
        shoulder, hand, elbow = init[J["Shoulder" + s]], init[J["Hand" + s]], init[J["Elbow" + s]]
        l1, l2 = lengths[(J["Shoulder" + s], J["Elbow" + s])], lengths[(J["Elbow" + s], J["Hand" + s])]
        assert abs(np.linalg.norm(elbow - shoulder) - l1) < 1e-3 and abs(np.linalg.norm(hand - elbow) - l2) < 1e-3
        # the elbow lies on a circle about the shoulder-hand axis: 720 points of it
        d = np.linalg.norm(hand - shoulder)
        n = (hand - shoulder) / d
        a = (l1 * l1 - l2 * l2 + d * d) / (2 * d)
        h = np.sqrt(l1 * l1 - a * a)
        u = np.cross(n, [0.0, 0.0, 1.0])
        u /= np.linalg.norm(u)
        v = np.cross(n, u)
        circle = [shoulder + a * n + h * (np.cos(t) * u + np.sin(t) * v) for t in np.linspace(0, 2 * np.pi, 720)]
        lowest = min(circle, key=lambda p: p[2])
        if trunk_radius > 0.2:  # the lowest bend lies deep in the blob; the elbow is outwards of it
            assert depth(lowest) > 0.09 and side * (elbow[0] - lowest[0]) > 0.02
        else:  # the lowest bend lies outside the hull; the elbow is inside it
            assert depth(lowest) < 0 and depth(elbow) > 0.01
        # the circle's point of least height plus distance of its depth from 5 cm: 36 bends 10
        # degrees apart (4 cm of arc) find it within 3 cm
        best = min(circle, key=lambda p: p[2] + abs(depth(p) - fit_init.InitParams().elbow_depth))
        assert np.linalg.norm(elbow - best) < 0.03
    # Where the graph has the whole arm, its bend comes from the graph: the true elbows here are
    # held out sideways at shoulder height, far from the lowest bend
    raised = pose.copy()
    for s, sign in (("L", 1), ("R", -1)):
        l1, l2 = lengths[(J["Shoulder" + s], J["Elbow" + s])], lengths[(J["Elbow" + s], J["Hand" + s])]
        out, forward = np.array([sign * 0.9, -0.4, -0.15]), np.array([-sign * 0.3, -0.9, 0.3])
        raised[J["Elbow" + s]] = raised[J["Shoulder" + s]] + l1 * out / np.linalg.norm(out)
        raised[J["Hand" + s]] = raised[J["Elbow" + s]] + l2 * forward / np.linalg.norm(forward)
    whole = fit.sample_graph_from_joints(raised)
    init = np.asarray(fit_init.init_joints_from_labels(whole.labelled, TEMPLATE, whole.graph))
    assert np.all(joint_errors(init[[J["ElbowL"], J["ElbowR"]]], raised[[J["ElbowL"], J["ElbowR"]]]) < 0.05)


def test_branch_edges_follow_the_tree_paths_between_labels():
    """Each bone's allowed edges are the tree path between its branch's labelled nodes, checked
    against a plain walk up the parent links."""
    rng = np.random.default_rng(4)
    pose = random_pose(rng)
    sg = fit.sample_graph_from_joints(pose)
    g = sg.graph
    allowed = np.asarray(fit._branch_edges(g, jnp.asarray(sg.labelled), jnp.ones(7, bool)))
    parent = np.asarray(g.parent)

    def to_root(node):
        path = []
        while node >= 0:
            path.append(node)
            node = parent[node]
        return path

    for b, (ia, ib) in enumerate(fit._BONE_BRANCH):
        pa, pb = to_root(int(sg.label_nodes[ia])), to_root(int(sg.label_nodes[ib]))
        expected = set(pa) ^ set(pb)  # nodes whose edge to their parent lies on the path
        assert set(np.flatnonzero(allowed[b]).tolist()) == expected, JOINTS[BONES[b][1]]
    # A missing label: that branch's bones may use every edge.
    mask = np.ones(7, bool)
    mask[LABELLED_JOINTS.index("HandL")] = False
    allowed = np.asarray(fit._branch_edges(g, jnp.asarray(sg.labelled), jnp.asarray(mask)))
    elbow = [b for b, (_, c) in enumerate(BONES) if JOINTS[c] == "ElbowL"][0]
    np.testing.assert_array_equal(allowed[elbow], np.asarray(g.mask))


def test_shoulder_axis_turns_the_shoulders_against_the_hips():
    J = skeleton.JOINT_INDEX
    pose = np.asarray(TEMPLATE.rest_positions, np.float64)
    labelled = pose[[J[j] for j in skeleton.LABELLED_JOINTS]].astype(np.float32)
    left = np.array([0.0, 1.0, 0.0], np.float32)  # the legs' left: +y
    turn = np.radians(35.0)
    chest = np.array([-np.sin(turn), np.cos(turn), 0.0], np.float32)  # +y turned 35 degrees about z
    base = np.asarray(fit_init.init_joints_from_labels(labelled, TEMPLATE, left_axis=left))
    turned = np.asarray(fit_init.init_joints_from_labels(labelled, TEMPLATE, left_axis=left, shoulder_axis=chest))

    def yaw(joints, a, b):
        v = joints[J[a]] - joints[J[b]]
        return np.degrees(np.arctan2(v[1], v[0]))

    # the hips keep the legs' axis; the shoulders take the chest's, turned 35 degrees from it
    assert yaw(turned, "HipL", "HipR") == pytest.approx(yaw(base, "HipL", "HipR"), abs=0.1)
    assert yaw(turned, "ShoulderL", "ShoulderR") - yaw(base, "ShoulderL", "ShoulderR") == pytest.approx(35.0, abs=0.5)
    # the chest's axis has no sign of its own (the torso's decides), and zeros mean none
    flipped = np.asarray(fit_init.init_joints_from_labels(labelled, TEMPLATE, left_axis=left, shoulder_axis=-chest))
    np.testing.assert_allclose(flipped, turned, atol=1e-5)
    none = np.asarray(fit_init.init_joints_from_labels(labelled, TEMPLATE, left_axis=left, shoulder_axis=np.zeros(3)))
    np.testing.assert_allclose(none, base, atol=1e-5)
    with pytest.raises((InputError, TypeCheckError), match="shoulder_axis"):
        fit_init.init_joints_from_labels(labelled, TEMPLATE, left_axis=left, shoulder_axis=np.zeros(2))
