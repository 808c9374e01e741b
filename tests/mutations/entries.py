"""The mutation entries: `(name, file, [(original text, broken text), ...], guarding tests)`.

Each entry breaks one guarded behaviour of the package on purpose; `harness.py` applies it
to a copy of the repository and runs the guarding tests, which must fail. The original text
is matched as code, not as layout: any whitespace, line breaks and trailing commas the
formatter chooses match it (see `harness.locate`).
"""

MUTATIONS = [
    (
        "topology-aware surrogate: the ReLU correction dropped",
        "neogrid_jax/_tree_mlp.py",
        [
            (
                "        return self.linear(p, q) + self.corrections(h)\n",
                "        return self.linear(p, q) + 0.0 * self.corrections(h)\n",
            ),
        ],
        "tests/test_tree_mlp.py -k beats_least_squares_and_contains",
    ),
    (
        "topology-aware surrogate: each block sees the next block's buses",
        "neogrid_jax/_tree_mlp.py",
        [
            (
                "        zb = jnp.concatenate([zb[..., 0, :, :], zb[..., 1, :, :]], axis=-1)\n",
                "        zb = jnp.roll(jnp.concatenate([zb[..., 0, :, :], zb[..., 1, :, :]], axis=-1), 1, axis=-2)\n",
            ),
        ],
        "tests/test_tree_mlp.py -k sees_its_own",
    ),
    (
        "topology-aware surrogate: the MILP embedding without its linear part",
        "neogrid_jax/_vvo/relu.py",
        [
            (
                "        self.g = -np.asarray(model.linear.W)[:, n + der]\n",
                "        self.g = 0.0 * np.asarray(model.linear.W)[:, n + der]\n",
            ),
        ],
        "tests/test_tree_mlp.py -k embedding_equals",
    ),
    (
        "hinge fit: the output layer stops at the per-branch start (no path refinement)",
        "neogrid_jax/_tree_mlp.py",
        [
            (
                "        if rel <= tol:\n            break\n",
                "        if True:\n            break\n",
            ),
        ],
        "tests/test_tree_mlp.py -k output_layer_is_the_least_squares",
    ),
    (
        "hinge fit: the tree form's linear part with its P and Q columns swapped",
        "neogrid_jax/_tree_mlp.py",
        [
            (
                "    alpha_p, alpha_q = a / span[:n], b / span[n:]\n",
                "    alpha_q, alpha_p = a / span[:n], b / span[n:]\n",
            ),
        ],
        "tests/test_tree_mlp.py -k exact_branch_linear",
    ),
    (
        "relative-to-iterate convergence, no divergence check",
        "neogrid_jax/_fixed_point.py",
        [
            (
                "converged = (res <= self.atol + self.rtol * scale) & ~nonfinite",
                "converged = (res <= self.atol + self.rtol * f_norm) & ~nonfinite",
            ),
            (
                "diverged = ~converged & ((f_norm > bound) | (res > bound))",
                "diverged = converged & False",
            ),
        ],
        "tests/test_fixed_point.py -k 'no_fixed_point or absolute_terms or per_sample'",
    ),
    (
        "gradient of a failed forward sample returned as a number",
        "neogrid_jax/_fixed_point.py",
        [
            (
                "grads = _where_leaves(grads, failed | (forward_result != RESULTS.successful))",
                "grads = _where_leaves(grads, failed)",
            ),
        ],
        "tests/test_fixed_point.py -k bad_samples_inside_vmap",
    ),
    (
        "closed loop reports success whatever the solver says",
        "neogrid_jax/_vvc.py",
        [
            (
                "        return v, finish(v, loop.check(sol.result, sol.value)), sol.stats.steps\n",
                "        return v, RESULTS.where(True, RESULTS.successful, sol.result), sol.stats.steps\n",
            ),
            (
                "        return v, finish(v, jax.vmap(loop.check)(sol.result, sol.value)), sol.stats.steps\n",
                "        return v, RESULTS.where(True, RESULTS.successful, sol.result), sol.stats.steps\n",
            ),
        ],
        "tests/test_vvc.py -k without_equilibrium",
    ),
    (
        "radial tree method: voltage angles negated",
        "neogrid_jax/_powerflow/radial.py",
        [
            (
                "        return jax.lax.complex(x[:n], x[n:])[np.asarray(self.inv)]",
                "        return jax.lax.complex(x[:n], -x[n:])[np.asarray(self.inv)]",
            ),
        ],
        "tests/test_powerflow.py -k 'tree_agrees'",
    ),
    (
        "radial tree method: gradient cut off at the power flow",
        "neogrid_jax/_powerflow/radial.py",
        [
            (
                "        ir, ii = _load_currents((p / self.base_mva)[order], (q / self.base_mva)[order],",
                "        ir, ii = _load_currents(jax.lax.stop_gradient(p / self.base_mva)[order], jax.lax.stop_gradient(q / self.base_mva)[order],",
            ),
        ],
        "tests/test_powerflow.py -k 'tree_gradient'",
    ),
    (
        "VVO answers not verified",
        "neogrid_jax/_vvo/milp.py",
        [
            (
                "            verify_vvo(self.model, self.feeder, p, q, sol)\n        return sol",
                "            pass\n        return sol",
            ),
        ],
        "tests/test_vvo.py -k every_answer_is_verified",
    ),
    (
        "no fallback to the plain MILP when a fast-path check fails",
        "neogrid_jax/_vvo/milp.py",
        [
            (
                "            except (FastPathError, VVOError):\n                pass  # fall back to the plain interval-bound MILP below",
                "            except (FastPathError, VVOError):\n                raise",
            ),
        ],
        "tests/test_vvo.py -k corrupted_bounds",
    ),
    (
        "fast path: incumbent outside the tightened bounds not checked",
        "neogrid_jax/_vvo/milp.py",
        [
            (
                "        if np.any(z_inc < low - slack) or np.any(z_inc > up + slack):",
                "        if False:",
            ),
        ],
        "tests/test_vvo.py -k alone",
    ),
    (
        "fast path: a MILP objective above the incumbent's not checked",
        "neogrid_jax/_vvo/milp.py",
        [
            (
                "        if obj > ub + VERIFY_TOL * max(1, self.feeder.n_bus):\n            raise FastPathError(\"the MILP's objective exceeds the incumbent's\")",
                "        if False:\n            raise FastPathError(\"the MILP's objective exceeds the incumbent's\")",
            ),
        ],
        "tests/test_vvo.py -k alone",
    ),
    (
        "fast path: a MILP that is not optimal accepted",
        "neogrid_jax/_vvo/milp.py",
        [
            (
                '        if status != "optimal":\n            raise FastPathError(f"the MILP ended {status!r}")',
                '        if False:\n            raise FastPathError(f"the MILP ended {status!r}")',
            ),
        ],
        "tests/test_vvo.py -k alone",
    ),
    (
        "fast path: the incumbent's cutoff never reaches HiGHS",
        "neogrid_jax/_vvo/milp.py",
        [
            (
                '                opts["objective_bound"] = float(cutoff)',
                "                pass",
            ),
        ],
        "tests/test_vvo.py -k alone",
    ),
    (
        "cache key without the settings",
        "neogrid_jax/_job/cache.py",
        [
            (
                "    return dict(settings=settings, feeder=",
                "    return dict(settings=None, feeder=",
            ),
        ],
        "tests/test_reproduce.py -k every_cache_key_field",
    ),
    (
        "cache key without the seed",
        "neogrid_jax/_job/spec.py",
        [
            (
                "cache_format=CACHE_FORMAT, feeder=feeder_name, seed=int(seed),",
                "cache_format=CACHE_FORMAT, feeder=feeder_name, seed=0,",
            ),
        ],
        "tests/test_reproduce.py -k every_cache_key_field",
    ),
    (
        "cache key without the feeder's fingerprint",
        "neogrid_jax/_job/cache.py",
        [
            (
                "feeder=target.feeder.fingerprint(),\n",
                "feeder=None,\n",
            ),
        ],
        "tests/test_reproduce.py -k every_cache_key_field",
    ),
    (
        "feeder fingerprint without the load fields",
        "neogrid_jax/_io.py",
        [
            (
                "    for f in dataclasses.fields(module):",
                "    for f in [f for f in dataclasses.fields(module) if not f.name.startswith('load_')]:",
            ),
        ],
        "tests/test_reproduce.py -k every_cache_key_field",
    ),
    (
        "cache key without the profiles' digest",
        "neogrid_jax/_job/cache.py",
        [
            (
                "                profiles=_profiles_digest(target.profiles), code=",
                "                profiles=None, code=",
            ),
        ],
        "tests/test_reproduce.py -k every_cache_key_field",
    ),
    (
        "cache key without the code's digest",
        "neogrid_jax/_job/cache.py",
        [
            (
                "code=_code_digest(),\n",
                "code=None,\n",
            ),
        ],
        "tests/test_reproduce.py -k every_cache_key_field",
    ),
    (
        "cache key without the library's version",
        "neogrid_jax/_job/cache.py",
        [
            (
                'VERSIONED = ("neogrid-jax", "jax",',
                'VERSIONED = ("jax",',
            ),
        ],
        "tests/test_reproduce.py -k every_cache_key_field",
    ),
    (
        "cache key without cvxpy's version",
        "neogrid_jax/_job/cache.py",
        [
            (
                '"numpy", "pandapower", "cvxpy", "highspy",',
                '"numpy", "pandapower", "highspy",',
            ),
        ],
        "tests/test_reproduce.py -k every_cache_key_field",
    ),
    (
        "cache key without the devices",
        "neogrid_jax/_job/cache.py",
        [
            (
                "versions=_versions(), devices=_devices())",
                "versions=_versions())",
            ),
        ],
        "tests/test_reproduce.py -k every_cache_key_field",
    ),
    (
        "stage keys without the earlier stages' file digests",
        "neogrid_jax/_job/cache.py",
        [
            (
                "            json.dumps([self.chain, name, self.files], sort_keys=True).encode()",
                "            json.dumps([self.chain, name], sort_keys=True).encode()",
            ),
        ],
        "tests/test_reproduce.py -k chains_file_digests",
    ),
    (
        "a stage record that is not an object is read as one",
        "neogrid_jax/_job/cache.py",
        [
            (
                '            if not isinstance(record, dict):\n                raise ValueError("the stage record is not a JSON object")\n',
                "",
            ),
        ],
        "tests/test_reproduce.py -k chains_file_digests",
    ),
    (
        "temporary files of a killed run left behind",
        "neogrid_jax/_job/cache.py",
        [
            (
                "        for p in stale:\n            p.unlink(missing_ok=True)",
                "        for p in stale:\n            pass",
            ),
        ],
        "tests/test_reproduce.py -k chains_file_digests",
    ),
    (
        "surrogate training rows drawn from held-out weeks",
        "neogrid_jax/_job/reproduce.py",
        [
            (
                'train1=pick(train, s["n_train_steps"])',
                'train1=pick(test, s["n_train_steps"])',
            ),
        ],
        "tests/test_profiles.py -k held_out_selection",
    ),
    (
        "VVC training rows drawn from held-out weeks",
        "neogrid_jax/_job/reproduce.py",
        [
            (
                'vvc_train=pick(train, s["vvc_train_steps"])',
                'vvc_train=pick(test, s["vvc_train_steps"])',
            ),
        ],
        "tests/test_profiles.py -k held_out_selection",
    ),
    (
        "a step whose power flow fails taken for the hot day",
        "neogrid_jax/_job/reproduce.py",
        [
            (
                "    ok = np.asarray(sol.converged)\n    if not ok.all():",
                "    ok = np.asarray(sol.converged)\n    if False:",
            ),
        ],
        "tests/test_profiles.py -k held_out_selection",
    ),
    (
        "closed-loop net loads at ports drawn to ground",
        "neogrid_jax/_powerflow/multiphase.py",
        [
            (
                "            rows.append(jax.nn.one_hot(feeder.port_a, n) - jax.nn.one_hot(feeder.port_b, n))",
                "            rows.append(jax.nn.one_hot(feeder.port_a, n))",
            ),
        ],
        "tests/test_multiphase_pipeline.py -k closed_loop_is_the_power_flow",
    ),
    (
        "port voltages read node to ground",
        "neogrid_jax/_grids/multiphase.py",
        [
            (
                "        vp = v[..., pa] - jnp.where(pb >= 0, v[..., jnp.maximum(pb, 0)], 0.0)",
                "        vp = v[..., pa]",
            ),
        ],
        "tests/test_multiphase.py -k agrees_with_opendss",
    ),
    (
        "linear model on node-to-ground ports",
        "neogrid_jax/_powerflow/linear.py",
        [
            (
                "        inc = jax.nn.one_hot(feeder.port_a, n) - jax.nn.one_hot(feeder.port_b, n)  # P (k, n)",
                "        inc = jax.nn.one_hot(feeder.port_a, n)  # P (k, n)",
            ),
        ],
        "tests/test_multiphase.py -k linear_model",
    ),
    (
        "line-to-line DERs mapped to node-to-ground ports",
        "neogrid_jax/_grids/opendss.py",
        [
            (
                "        der_port=jnp.asarray(branch_sites(nodes, nodes_b, port_a, port_b)),",
                "        der_port=jnp.asarray(branch_sites(nodes, np.full_like(nodes_b, -1), port_a, port_b)),",
            ),
        ],
        "tests/test_multiphase.py -k delta_feeder_ports",
    ),
    (
        "der= sites get zero capacity without q_hat",
        "neogrid_jax/_grids/opendss.py",
        [
            (
                "        cap = _site_capacity(loads, nodes, nodes_b, var_ratio)",
                "        cap = _site_capacity(loads, nodes, nodes_b, var_ratio) * (der is None)",
            ),
        ],
        "tests/test_multiphase.py -k bad_import_options",
    ),
    (
        "a second solution never flagged",
        "neogrid_jax/_powerflow/multiphase.py",
        [
            (
                "                ambiguous = ambiguous | (ok & (other.result == RESULTS.successful) & apart)",
                "                ambiguous = ambiguous & apart",
            ),
        ],
        "tests/test_multiphase.py -k second_starts",
    ),
    (
        "multiphase gradient cut at the net loads",
        "neogrid_jax/_powerflow/multiphase.py",
        [
            (
                "    net = None if net_p is None else (net_p * 1e6, net_q * 1e6)",
                "    net = None if net_p is None else (jax.lax.stop_gradient(net_p) * 1e6, jax.lax.stop_gradient(net_q) * 1e6)",
            ),
        ],
        "tests/test_multiphase.py -k gradients",
    ),
    (
        "multiphase tree gradient cut at the injections",
        "neogrid_jax/_powerflow/multiphase.py",
        [
            (
                "        return self._to_nodes(self.tree.solve(self._to_buses(rhs)), rhs.shape[-1])",
                "        return self._to_nodes(self.tree.solve(self._to_buses(jax.lax.stop_gradient(rhs))), rhs.shape[-1])",
            ),
        ],
        "tests/test_multiphase.py -k 'gradients and tree'",
    ),
    (
        "Anderson never reports divergence",
        "neogrid_jax/_fixed_point.py",
        [
            (
                "    divergence: float = 1e8\n    norm: Callable[[PyTree], Array] = _max_norm\n\n    def __check_init__(self):\n        if self.history < 1:",
                "    divergence: float = 1e300\n    norm: Callable[[PyTree], Array] = _max_norm\n\n    def __check_init__(self):\n        if self.history < 1:",
            ),
        ],
        "tests/test_fixed_point.py -k no_fixed_point",
    ),
    (
        "a collapsed voltage reported as a solution",
        "neogrid_jax/_powerflow/base.py",
        [
            (
                "        RESULTS.where(ok & collapsed, RESULTS.nonphysical, result),",
                "        result,",
            ),
        ],
        "tests/test_powerflow.py -k collapsed",
    ),
    (
        "an empty multiphase batch accepted",
        "neogrid_jax/_checks.py",
        [
            (
                "    if x.ndim == 2 and x.shape[0] == 0:",
                "    if False:",
            ),
        ],
        "tests/test_multiphase.py -k bad_power_flow_inputs",
    ),
    (
        "multiphase batches of different sizes broadcast",
        "neogrid_jax/_checks.py",
        [
            (
                "    if len(set(sizes.values())) > 1:",
                "    if False:",
            ),
        ],
        "tests/test_multiphase.py -k bad_power_flow_inputs",
    ),
    (
        "a profiled element at the slack bus dropped silently",
        "neogrid_jax/_grids/pandapower_profiles.py",
        [
            (
                "    if at_slack.any():",
                "    if False:",
            ),
        ],
        "tests/test_profiles.py -k bad_profiles",
    ),
    (
        "NaN in a static value or scaling let through",
        "neogrid_jax/_grids/pandapower_profiles.py",
        [
            (
                "            bad = active & ~np.isfinite(tab[col].to_numpy(float))",
                "            bad = active & False",
            ),
        ],
        "tests/test_profiles.py -k bad_profiles",
    ),
    (
        "MILP bounds collapsed (no binary is ever free)",
        "neogrid_jax/_vvo/relu.py",
        [
            (
                "        return z0 + np.minimum(a * lo, a * hi).sum(1), z0 + np.maximum(a * lo, a * hi).sum(1)",
                "        return z0 + 0 * lo.sum(), z0 + 0 * hi.sum()",
            ),
        ],
        "tests/test_vvo.py -k brute_force",
    ),
    (
        "LS LP built with the wrong sensitivity",
        "neogrid_jax/_vvo/milp.py",
        [
            (
                "    return _affine(model, -np.asarray(model.W)[:, feeder.n_bus + der])",
                "    return _affine(model, -0.9 * np.asarray(model.W)[:, feeder.n_bus + der])",
            ),
        ],
        "tests/test_vvo.py -k lp_models_verified_within_limits_and_optimal",
    ),
    (
        "AC closed loop gradient cut at the rule",
        "neogrid_jax/_vvc.py",
        [
            (
                "            return pmap.step(x, p, q.at[der].add(-rule(pmap.volts(x)[der])), scale)",
                "            return pmap.step(x, p, q.at[der].add(-jax.lax.stop_gradient(rule(pmap.volts(x)[der]))) + 0 * rule.v_ref.sum(), scale)",
            ),
        ],
        "tests/test_vvc.py -k exact_ac_deq_gradient",
    ),
    (
        "surrogate closed loop gradient cut at the rule",
        "neogrid_jax/_vvc.py",
        [
            (
                "        return model(p, q.at[der].add(-rule(z)))",
                "        return model(p, q.at[der].add(-jax.lax.stop_gradient(rule(z))))",
            ),
        ],
        "tests/test_vvc.py -k mlp_deq_gradient",
    ),
    (
        "projection without the vertices",
        "neogrid_jax/_rules.py",
        [
            (
                "    return jnp.concatenate(points, axis=1), jnp.concatenate(ok, axis=1)",
                "    return jnp.concatenate(points[:2], axis=1), jnp.concatenate(ok[:2], axis=1)",
            ),
        ],
        "tests/test_vvc.py -k qp",
    ),
    (
        "DEQ gradient by unrolling the solver's steps",
        "neogrid_jax/_vvc.py",
        [
            (
                "        v, _, _ = _equilibria(model, feeder, rule, p, q, solver, True, p.shape[0], scale)",
                "        v = unrolled_loop(model, feeder, rule, p, q, solver.max_steps, scale)",
            ),
        ],
        "tests/test_vvc.py -k memory_does_not_grow",
    ),
    (
        "stage files trusted without their digests",
        "neogrid_jax/_job/cache.py",
        [
            (
                "                if file_digest(self.out / file) != expected:",
                "                if False:",
            ),
        ],
        "tests/test_reproduce.py -k stage_cache",
    ),
    (
        "profiles digest not checked",
        "neogrid_jax/_io.py",
        [
            (
                '    if array_digest(*out, *(a for a in extra if a is not None)) != meta.get("digest"):',
                "    if False:",
            ),
        ],
        "tests/test_profiles.py -k save_load",
    ),
    (
        "interrupted stage keeps its old record",
        "neogrid_jax/_job/cache.py",
        [
            (
                "        self._record_path(name).unlink(missing_ok=True)\n",
                "",
            ),
        ],
        "tests/test_reproduce.py -k end_to_end",
    ),
    (
        "storage counted twice in the pandapower closed loop",
        "neogrid_jax/_tool_loops.py",
        [
            (
                '    for element in ("load", "sgen", "storage"):',
                '    for element in ("load", "sgen"):',
            ),
        ],
        "tests/test_profiles.py -k der_controller",
    ),
    (
        "flat start behind the 150-degree transformer",
        "neogrid_jax/_tool_loops.py",
        [
            (
                'init="auto", max_iteration=50,',
                'init="flat", max_iteration=50,',
            ),
        ],
        "tests/test_profiles.py -k der_controller",
    ),
    (
        "element scaling ignored in the aggregation",
        "neogrid_jax/_grids/pandapower_profiles.py",
        [
            (
                "        weight = np.where(active, sign * tab.scaling.to_numpy(float), 0.0)",
                "        weight = np.where(active, sign, 0.0)",
            ),
        ],
        "tests/test_profiles.py -k scaling_and_in_service",
    ),
    (
        "no tol check in power_flow",
        "neogrid_jax/_powerflow/radial.py",
        [
            (
                '    p, q = check_pq(p, q, feeder.n_bus, what=f"feeder {feeder.name!r}")\n    check_tol(tol, p.dtype)\n',
                '    p, q = check_pq(p, q, feeder.n_bus, what=f"feeder {feeder.name!r}")\n',
            ),
        ],
        "tests/test_powerflow.py -k bad_method_dtype_and_tol",
    ),
    (
        "Lagrangian bounds without the column bounds",
        "neogrid_jax/_vvo/fast_path.py",
        [
            (
                "            return beta * slope + np.minimum(r * lu, r * hu).sum(axis=1)",
                "            return beta * slope + (r * lu).sum(axis=1)",
            ),
        ],
        "tests/test_vvo.py -k lagrangian",
    ),
    (
        "no float32 tolerance check",
        "neogrid_jax/_checks.py",
        [
            (
                "    if tol < 10 * eps:",
                "    if False:",
            ),
        ],
        "tests/test_powerflow.py -k bad_method_dtype_and_tol",
    ),
    (
        "multiphase loads keep their own law below Vminpu",
        "neogrid_jax/_powerflow/multiphase.py",
        [
            (
                "    special = (region >= 0) | (model == 2)",
                "    special = ((region >= 0) & (vm > v95)) | (model == 2)",
            ),
        ],
        "tests/test_multiphase.py -k load_laws",
    ),
    (
        "multiphase distances left at OpenDSS's zeros",
        "neogrid_jax/_grids/opendss.py",
        [
            (
                '        dist[k] = bus_dist.get(node.split(".")[0], np.nan)',
                "        dist[k] = c.ActiveBus.Distance",
            ),
        ],
        "tests/test_multiphase.py -k distances",
    ),
    (
        "block tree without merging near-singular buses",
        "neogrid_jax/_grids/multiphase.py",
        [
            (
                "        if up[b] >= 0 and np.linalg.cond(np.asarray(y)[np.ix_(idx, idx)]) > COND_MAX:",
                "        if False:",
            ),
        ],
        "tests/test_multiphase.py -k 'agrees_with_opendss or tree_and_dense'",
    ),
    (
        "Lagrangian bounds at the duals' own scale only",
        "neogrid_jax/_vvo/fast_path.py",
        [
            (
                "        return np.maximum(best, at(np.where(np.isfinite(b_star), b_star, 1.0)))",
                "        return best",
            ),
        ],
        "tests/test_vvo.py -k lagrangian_bounds_are_valid_and_tight",
    ),
    (
        "no cold retry of an undecided warm LP",
        "neogrid_jax/_highs.py",
        [
            (
                "        if status not in verdicts:",
                "        if False:",
            ),
        ],
        "tests/test_vvo.py -k retries_a_warm_start",
    ),
    (
        "stability penalty rewards unstable units",
        "neogrid_jax/_surrogates.py",
        [
            (
                "        return -jnp.tanh(1.0 + low * up)",
                "        return jnp.tanh(1.0 + low * up)",
            ),
        ],
        "tests/test_vvo.py -k stability_penalty",
    ),
    (
        "a grid module importing the job (an upward import)",
        "neogrid_jax/_grids/tree.py",
        [
            (
                "from jaxtyping import Array, Complex\n",
                "from jaxtyping import Array, Complex\n\nfrom .._job import spec  # noqa: F401\n",
            ),
        ],
        "tests/test_layers.py -k down_or_sideways",
    ),
    (
        "a circle held together by an import inside a function",
        "neogrid_jax/_grids/radial.py",
        [
            (
                "from .tree import levels, spanning_tree\n",
                "from .tree import levels, spanning_tree\n\n\ndef _late():\n    from .. import _vvc  # noqa: F401\n",
            ),
        ],
        "tests/test_layers.py -k down_or_sideways",
    ),
    (
        "cvxpy imported outside its one module",
        "neogrid_jax/_vvo/exact.py",
        [
            (
                "import jax\nimport jax.numpy as jnp\n",
                "import cvxpy  # noqa: F401\nimport jax\nimport jax.numpy as jnp\n",
            ),
        ],
        "tests/test_layers.py -k optional_and_slow_packages",
    ),
    (
        "field: OpenDSS's default var reference (VARAVAL)",
        "neogrid_jax/_field.py",
        [("RefReactivePower=VARMAX voltage_curvex_ref", "voltage_curvex_ref")],
        "tests/test_field.py -k 'settles and ieee123'",
    ),
    (
        "field: a line-to-line inverter monitors its first node to ground",
        "neogrid_jax/_field.py",
        [('hysteresis_offset=0" + (mon or "")', 'hysteresis_offset=0"')],
        "tests/test_field.py -k 'settles and ieee37'",
    ),
    (
        "field: a line-to-line site on a two-phase bus monitored by its node numbers",
        "neogrid_jax/_field.py",
        [('mon = ll and f" monBus=[{_mon_bus(feeder, site)}]', 'mon = ll and f" monBus=[{site}]')],
        "tests/test_field.py -k 'settles and two-phase'",
    ),
    (
        "field: own PVSystems without their cut-in",
        "neogrid_jax/_grids/opendss_year.py",
        [("    on = panel >= el.cutin / 100.0 * el.kva", "    on = panel >= 0.0")],
        "tests/test_field.py -k own_pvsystems_give",
    ),
    (
        "field: own PVSystems without their temperature derating",
        "neogrid_jax/_grids/opendss_year.py",
        [
            (
                "    panel = el.irradiance * mult * el.pmpp * factor",
                "    panel = el.irradiance * mult * el.pmpp",
            )
        ],
        "tests/test_field.py -k own_pvsystems_give",
    ),
    (
        "field: own PVSystems not clipped at their kVA",
        "neogrid_jax/_grids/opendss_year.py",
        [
            (
                "np.minimum(panel, el.pmpp * el.pct_pmpp / 100.0), el.kva)",
                "panel, el.pmpp * el.pct_pmpp / 100.0)",
            )
        ],
        "tests/test_field.py -k own_pvsystems_give",
    ),
    (
        "field: the script's cut-in not re-expressed for the new kVA",
        "neogrid_jax/_field.py",
        [("            cut = el.cutin * (el.kva / n) / kva", "            cut = el.cutin")],
        "tests/test_field.py -k own_pvsystems_in",
    ),
    (
        "scale: the job builds the dense year for its scenario rows",
        "neogrid_jax/_job/reproduce.py",
        [
            (
                "        rows = year.subset(idx)  # a factored year builds only these rows",
                "        rows, idx_ = year, idx",
            ),
            (
                "        out = (np.asarray(rows.p), np.asarray(rows.q))",
                "        out = (np.asarray(rows.p)[idx_], np.asarray(rows.q)[idx_])",
            ),
            (
                "        return out if rows.load_scale is None else (*out, np.asarray(rows.load_scale))",
                "        return out if rows.load_scale is None else (*out, np.asarray(rows.load_scale)[idx_])",
            ),
        ],
        "tests/test_reproduce.py -k quick_simbench_lv",
    ),
    (
        "scale: factored year without the elements' scaling",
        "neogrid_jax/_grids/simbench.py",
        [
            (
                "entries[col].append((columns[key], target[e], weight[e] * value[e]))",
                "entries[col].append((columns[key], target[e], np.sign(weight[e]) * value[e]))",
            )
        ],
        "tests/test_profiles.py -k factored",
    ),
    (
        "scale: a factored subset drops its rows' basis",
        "neogrid_jax/_profiles.py",
        [
            (
                "ProfileFactors(f.basis[index], f.p_weights, f.q_weights), der_p)",
                "ProfileFactors(f.basis[: len(self.step[index])], f.p_weights, f.q_weights), der_p)",
            )
        ],
        "tests/test_profiles.py -k factored",
    ),
    (
        "scale: the sparse Kron reduction reads the updated pivot of the wrong bus",
        "neogrid_jax/_grids/pandapower.py",
        [
            (
                "        diag[p] -= ysub[p, i] * ysub[i, p] / diag[i]",
                "        diag[p] -= ysub[p, i] * ysub[i, p] / diag[p]",
            )
        ],
        "tests/test_feeder.py",
    ),
    (
        "field: an own PVSystem controlled in place keeps the circuit's rounded kV",
        "neogrid_jax/_field.py",
        [
            (
                'f"Edit {el_name} enabled=yes kV={float(kv[k])!r} {rating}"',
                'f"Edit {el_name} enabled=yes {rating}"',
            )
        ],
        "tests/test_field.py -k own_pvsystems_in",
    ),
    (
        "field: pandapower DERControllers without the step's active power",
        "neogrid_jax/_field.py",
        [
            (
                "                           data_source=source, p_profile=profiles,",
                "                           data_source=None, p_profile=profiles,",
            )
        ],
        "tests/test_field.py -k to_pandapower",
    ),
    (
        "field: load shapes read one step late",
        "neogrid_jax/_grids/opendss_year.py",
        [
            (
                "    hours = (np.arange(n_t) + 1) * step  # OpenDSS's time after each step's increment",
                "    hours = (np.arange(n_t) + 2) * step",
            )
        ],
        "tests/test_field.py -k 'circuits_own or yearly_day'",
    ),
    (
        "field: profile tables with duplicate time stamps accepted",
        "neogrid_jax/_grids/pandapower_profiles.py",
        [
            ("    if np.any(step == 0):\n", "    if False:\n"),
            ("    if np.any(step <= 0) or np.any(step != step[0]):", "    if np.any(step < 0):"),
        ],
        "tests/test_profiles.py -k bad_profile_tables",
    ),
    (
        "field: the settings table's stability margin from the wrong row sums",
        "neogrid_jax/_field.py",
        [
            (
                "margin = 1.0 - np.asarray(rule.alpha * stability_row_sums(feeder))",
                "margin = 1.0 - np.asarray(rule.alpha * stability_row_sums(feeder)) ** 2",
            )
        ],
        "tests/test_field.py -k settings_table",
    ),
    (
        "field: to_pandapower ignores the sgens' scaling (added 2026-12-25)",
        "neogrid_jax/_field.py",
        [("        rated = float(sn @ scaling)\n", "        rated = float(sn.sum())\n")],
        "tests/test_field.py -k divides_the_sgen_scaling_out",
    ),
    (
        "field: pandapower's relative convergence test in AbsoluteDERController (added 2026-12-25)",
        "neogrid_jax/_grids/pandapower_control.py",
        [
            (
                "            return bool(np.all(dq <= self.max_q_error) and np.all(dp <= self.max_p_error))",
                "            return bool(np.allclose(self.target_q_mvar, self.q_mvar, atol=self.max_q_error))",
            )
        ],
        "tests/test_field.py -k divides_the_sgen_scaling_out",
    ),
    (
        "field: to_pandapower compares bus names only (added 2026-12-25)",
        "neogrid_jax/_field.py",
        [
            (
                "    bus_map = pandapower_bus_map(net, feeder, check_network=True)",
                "    bus_map = pandapower_bus_map(net, feeder)",
            )
        ],
        "tests/test_field.py -k not_built_from",
    ),
    (
        "field: to_pandapower twice adds a second DERController (added 2026-12-25)",
        "neogrid_jax/_field.py",
        [("        again = sorted(set(idx) & controlled)\n", "        again = []\n")],
        "tests/test_field.py -k not_built_from",
    ),
    (
        "field: settings distance without the branch from the source (added 2026-12-25)",
        "neogrid_jax/_field.py",
        [
            (
                "        dist[i] = (dist[parent[i]] if parent[i] >= 0 else 0.0) + z[i]",
                "        dist[i] = (dist[parent[i]] + z[i]) if parent[i] >= 0 else 0.0",
            )
        ],
        "tests/test_field.py -k distance_counts",
    ),
    (
        "field: export writes a rule outside its bounds (added 2026-12-25)",
        "neogrid_jax/_field.py",
        [
            (
                "    _check_exportable(rule, feeder)\n    table = settings_table(rule, feeder, pmpp_kw=pmpp_kw)",
                "    table = settings_table(rule, feeder, pmpp_kw=pmpp_kw)",
            )
        ],
        "tests/test_field.py -k outside_its_bounds",
    ),
    (
        "field: settings rows per site, not per sgen (added 2026-12-25, issue 48)",
        "neogrid_jax/_field.py",
        [
            (
                '    devices = [[(d, n, kva, "") for d, n, kva in site] for site in feeder.der_devices] or [',
                '    devices = [[(d, n, kva, "") for d, n, kva in site[:1]] for site in feeder.der_devices] or [',
            )
        ],
        "tests/test_field.py -k name_each_sgen",
    ),
    (
        "field: read_settings keeps one device's q_bar, not the site's (added 2026-12-25, issue 48)",
        "neogrid_jax/_field.py",
        [
            (
                "        q_bar[i] += row[3] / 1e3\n",
                "        q_bar[i] = row[3] / 1e3\n",
            )
        ],
        "tests/test_field.py -k name_each_sgen",
    ),
    (
        "registry: a feeder kind without one of its operations (added 2026-12-25, issue 48)",
        "neogrid_jax/_field.py",
        [
            (
                "@distance_unit.register\ndef _(feeder: MultiphaseFeeder) -> str:",
                "def _(feeder: MultiphaseFeeder) -> str:",
            )
        ],
        "tests/test_registry.py",
    ),
    (
        "vvo: a surrogate's solve takes load_scale silently (added 2026-12-25, issue 48)",
        "neogrid_jax/_vvo/milp.py",
        [("        no_load_scale(load_scale)\n", "")],
        "tests/test_vvo.py -k one_interface",
    ),
    (
        "field: networks saved before the controller moved no longer load (added 2026-12-25)",
        "neogrid_jax/_vvc.py",
        [('    if name == "AbsoluteDERController":', '    if name == "NoSuchController":')],
        "tests/test_field.py -k saved_network",
    ),
    (
        "field: the script's label unchecked (added 2026-12-25)",
        "neogrid_jax/_field.py",
        [("    d = feeder.n_der\n    _check_label(label)\n", "    d = feeder.n_der\n")],
        "tests/test_field.py -k would_run_wrong",
    ),
    (
        "field: OpenDSS year loop steps past the year's end (added 2026-12-25)",
        "neogrid_jax/_tool_loops.py",
        [("    if np.any((out < 0) | (out >= n_steps)):", "    if np.any(out < 0):")],
        "tests/test_field.py -k would_run_wrong",
    ),
    (
        "opendss: a negative PV rating accepted (added 2026-12-25)",
        "neogrid_jax/_grids/opendss_year.py",
        [
            (
                '    if not np.all(np.isfinite(pmpp) & (pmpp >= 0)):\n        raise ValueError(f"`pmpp_kw` must be finite and non-negative (kW)',
                '    if False:\n        raise ValueError(f"`pmpp_kw` must be finite and non-negative (kW)',
            )
        ],
        "tests/test_field.py -k would_run_wrong",
    ),
    (
        "opendss: an unknown load shape raises the engine's own error (added 2026-12-25)",
        "neogrid_jax/_grids/opendss_year.py",
        [
            (
                "    except Exception:  # the engine's DSSException: no such load shape",
                "    except ZeroDivisionError:  # the engine's DSSException: no such load shape",
            )
        ],
        "tests/test_field.py -k would_run_wrong",
    ),
    (
        "profile table: two columns for one element, the second silently wins (added 2026-12-25)",
        "neogrid_jax/_grids/pandapower_profiles.py",
        [("        if int(parts[2]) in group:\n", "        if False:\n")],
        "tests/test_profiles.py -k bad_profile_tables",
    ),
    (
        "profile table: seconds cut from the written stamps (added 2026-12-25)",
        "neogrid_jax/_grids/pandapower_profiles.py",
        [
            (
                'np.datetime_as_string(times, unit="m" if whole_minutes else "s")',
                'np.datetime_as_string(times, unit="m")',
            )
        ],
        "tests/test_profiles.py -k writes_only",
    ),
    (
        "simbench: a zero-rated placeholder sgen makes the grid unusable (added 2026-12-25)",
        "neogrid_jax/_grids/der_limits.py",
        [
            (
                "    return [int(g) for g in sgen.index[(sn == 0) & (p == 0) & (q == 0)]]",
                "    return []",
            )
        ],
        "tests/test_profiles.py -k idle_sgens",
    ),
    (
        "closed loop: float32 runs into max_steps without a word (added 2026-12-25)",
        "neogrid_jax/_vvc.py",
        [("    _check_solver_precision(solver, p.dtype)\n", "")],
        "tests/test_vvc.py -k float32",
    ),
    (
        "cache: the profiles' digest without the DER powers (added 2026-12-25)",
        "neogrid_jax/_job/cache.py",
        [
            (
                "    if profiles.der_p is not None:\n        arrays += (np.asarray(profiles.der_p),)\n",
                "",
            )
        ],
        "tests/test_reproduce.py -k every_cache_key_field",
    ),
    (
        "cache: the profiles' digest without the start (added 2026-12-25)",
        "neogrid_jax/_job/cache.py",
        [("array_digest(*arrays), start=profiles.start,", "array_digest(*arrays), start=None,")],
        "tests/test_reproduce.py -k every_cache_key_field",
    ),
    (
        "sharding: each process solves the whole year (added 2026-12-25)",
        "benchmarks/multihost_cpu.py",
        [
            (
                "    year_v, year_s, year_rows = year_voltages(*read_case(case), mesh)",
                "    year_v, year_s, year_rows = year_voltages(*read_case(case), None)",
            )
        ],
        "tests/test_sharding.py -k two_processes",
    ),
    (
        "profiles: simbench's empty storage frame refuses a scenario-0 grid (added 2026-12-25)",
        "neogrid_jax/_grids/pandapower_profiles.py",
        [("        if n_cols == 0 and len(frame) == 0:\n", "        if False:\n")],
        "tests/test_profiles.py -k empty_storage",
    ),
    (
        "field: every settings row with the first inverter's phases (added 2026-12-25)",
        "neogrid_jax/_field.py",
        [
            (
                '"phases": ["".join(letters.get(x, x) for x in n.split(".")[1:]) for n in names],',
                '"phases": ["".join(letters.get(x, x) for x in names[0].split(".")[1:]) for n in names],',
            )
        ],
        "tests/test_field.py -k settings_table_holds_the_rule",
    ),
    (
        "field: the multiphase job writes no InvControl scripts (added 2026-12-25)",
        "neogrid_jax/_field.py",
        [
            (
                '        if isinstance(feeder, MultiphaseFeeder):\n            out["dss"]',
                '        if False:\n            out["dss"]',
            )
        ],
        "tests/test_reproduce.py -k multiphase_on_the_circuits_own_year",
    ),
    (
        "field: to_pandapower counts a placeholder sgen into its DER (added 2026-12-25)",
        "neogrid_jax/_field.py",
        [
            (
                "    sgen = net.sgen[net.sgen.in_service.astype(bool) & ~net.sgen.index.isin(idle_sgens(net))]",
                "    sgen = net.sgen[net.sgen.in_service.astype(bool)]",
            )
        ],
        "tests/test_field.py -k divides_the_sgen_scaling_out",
    ),
    (
        "every core: the user's device count overridden",
        "neogrid_jax/_devices.py",
        [
            (
                "    if int(jax.config.jax_num_cpu_devices) > 0 or os.environ.get(_USER_ENV):",
                "    if False:",
            ),
        ],
        "tests/test_sharding.py -k one_cpu_device",
    ),
    (
        "every core: the command line never asks for them",
        "neogrid_jax/_cli.py",
        [("        args.devices = use_every_core()", "        args.devices = 'left alone'")],
        "tests/test_sharding.py -k one_cpu_device",
    ),
    (
        "uncertainty: a forecast that sees the future",
        "neogrid_jax/_forecast.py",
        [("    k0 = math.ceil(horizon / per_day)\n", "    k0 = 0\n")],
        "tests/test_uncertainty.py -k never_sees_the_future",
    ),
    (
        "uncertainty: error scenarios drawn from the held-out weeks",
        "neogrid_jax/_forecast.py",
        [
            (
                "        pred, ok = _predict(method, x, kind, train, train_rows, horizon, per_day)\n"
                "        e_rows, e = train_rows[ok], x[train_rows[ok]] - pred[ok]\n",
                "        pred, ok = _predict(method, x, kind, everything, test_rows, horizon, per_day)\n"
                "        e_rows, e = test_rows[ok], x[test_rows[ok]] - pred[ok]\n",
            ),
        ],
        "tests/test_uncertainty.py -k training_weeks_only",
    ),
    (
        "uncertainty: a chance constraint that ignores one scenario",
        "neogrid_jax/_vvo/stochastic.py",
        [
            (
                "            for k in range(s):\n                for sign, bound, reach in",
                "            for k in range(1, s):\n                for sign, bound, reach in",
            ),
        ],
        "tests/test_uncertainty.py -k binding_chance_constraint",
    ),
]
