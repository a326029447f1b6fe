"""
The LiPo jerk QP: the smallest-jerk perturbation of a reference inside a box, on OSQP.

Problem (per joint j, the joints are independent)::

    minimise    sum_k (third difference of x_ref[:, j] + eps[:, j] at row k)^2
    subject to  eps[i, j] = 0                                for i < free_from
                eps_lower[i, j] <= eps[i, j] <= eps_upper[i, j]  for i >= free_from

Rows ``0 .. HISTORY_STEPS - 1`` of ``x_ref`` are samples that already ran, so the cost also
penalises the seam with them. ``eps = 0`` is always feasible.

How it is solved, and why (measured on the 2-core development machine, 50 x 7 unless said):

* The frozen rows are eliminated. Only the third-difference rows that touch a free sample
  depend on ``eps``; there are exactly as many of them as free samples, so per joint the cost is
  ``|L e + r|^2`` with ``L`` unit lower triangular (n x n) and ``r`` the reference's jerk on those
  rows. All joints go into one OSQP problem (one call instead of J), variables sample-major so
  that the (n, J) arrays are OSQP's vectors as they are.
* ``H = L^T L`` is badly conditioned (about n^6), which makes ADMM slow. What helped most is
  choosing OSQP's step size ``rho`` per instance: the best ``rho`` grows with how hard the box
  fights the reference, and ``rho = 0.0168 * s^1.15``, ``s`` = RMS jerk of the reference over the
  RMS half-width of the box, fits the best grid value within a factor of 1.7 on bounds from
  0.001 to 0.05 rad, chunk lengths 50 to 200 and blend zones of 0 to 10 steps. It is rounded
  to a sqrt(2) grid so that consecutive chunks rarely pay for a refactorisation (~15 us).
  OSQP's adaptive rho, at any interval, did worse (worst gaps of several %).
* Rounds of 34 iterations, no OSQP termination check (a check costs about two iterations;
  8 % less time per round, the same iterates): ~0.2 ms of OSQP plus ~0.1 ms of Python per
  round. 34 rather than 40: on real transitions the median solve then takes 0.87-0.91x the
  exact solver's time instead of 0.97-1.04x (mean 41-43 iterations instead of 42-45, one
  round usually certifies); 30 needed second rounds too often (0.92-1.28x). What ends the
  rounds is a certificate, not OSQP's residuals: for any point e the convex objective F obeys
  ``F* >= F(e) + min over the box of grad F(e) . (z - e)``, closed-form for a box (the
  Lagrangian dual at the multipliers -grad F(e)). Per joint (the joints are independent) the
  best bound over the rounds, from both the projected and the raw iterate (the raw one is
  often the better dual point; with the projected one alone the bound was 20-100x the true
  gap), and the best projected iterate are kept; rounds continue until
  ``best - bound <= GAP_TARGET * bound`` (1 %) or ``max_rounds`` or the time budget is used.
  The bound is 2-5x the true gap near the optimum (measured on 2000 QPs), and
  ``SmoothResult.gap_bound`` reports it. It replaced "continue while the answer keeps < 10 % of
  the reference's jerk", which never fired on real transitions (their optimum keeps 15-25 %)
  and left gaps up to 9 % there. bench_qp, 200 QPs per row, one run, worst gap before / now:
  offsets on 1 joint 0.60 / 0.16 %, 2 joints 0.44 / 0.23 %, gripper step 7.9 / 0.25 %, mixed
  5.5 / 0.22 %, closed-loop policy 3.8 / 0.24 %, paper-like 50 x 7 0.34 / 0.12 %; median time
  over piqp's 0.74-0.79x before, 0.95-1.1x now on the transitions (loaded machine, ratios
  move by +-0.1 between runs) and 2.3x on the closed-loop QPs (2-4 rounds).
* rho per round. On real transitions one joint is often far stiffer than the rest (a gripper
  step fights a 3 mrad box): one round at the RMS fit left up to 9.3 % on a gripper step and
  2.9 % on a mixed transition (150 QPs per family), at twice the rho fitted to the stiffest
  joint 0.6 % / 0.8 % (and less on the paper-like instances too). Smooth closed-loop chunks
  (the optimum keeps ~1 % of the reference's jerk) want the opposite: a smaller rho for ADMM's
  slow smooth modes. So round 1 uses 2x the stiffest joint's fit and round k + 1 the RMS fit
  times 0.5^k; each change is one refactorisation (~15 us). Mean (max) rounds to a certified
  1 %, 60 QPs per family: offsets on 1 / 2 joints 1.10 (2) / 1.08 (2), gripper step 1.03 (2),
  mixed 1.15 (2), closed-loop 2.43 (4). Starting at the RMS fit and then alternating it halved
  with the stiffest: 1.13, 1.12, 1.43, 1.50, 2.77 (5); a constant RMS rho: up to 6 rounds.
* ``DEFAULT_MAX_ROUNDS`` (``qp_max_rounds``) 3, was 6 (issue 12: in the one-process demo chunk
  -> plan p99 rose to 11-30 ms with the certified rounds), decided by gap and runtime side by
  side (2026-12-18, load average 3-8 on the 2 cores, so times as ratios within one run). Gap
  (true, against piqp at 1e-10): on 360 closed-loop QPs (bench_qp's ``policy`` family, the one
  that needs most rounds) the certificate reached 1 % after 1 / 2 / 3 / 4 rounds on 2 / 177 /
  156 / 25 of them, and the worst true gap with at most 1 / 2 / 3 / 4 / 6 rounds was 23 / 2.1 /
  0.61 / 0.24 / 0.24 %; on the transition families 3 rounds gave the same worst gaps as 6
  (bench_qp, 150 QPs a family, three runs: 0.13-0.26 %; policy 0.35 % against 0.21 %). So 3
  is the fewest that keeps every bench_qp family within 1 % (2 left 1.5-2.1 % on the policy
  QPs, 1 up to 23 %); the certificate then sometimes stops short of certifying 1 % while the
  true gap is below it (the bound is 2-5x the true gap). Runtime: bench_runtime's stream QPs
  (smooth motion with a per-chunk bias of up to 10 mrad: the optimum keeps ~1.5 % of the
  reference's jerk, the most rounds of anything measured) take 4.7 rounds on average with 6
  (worst true gap 1.5 %) and 3.0 with 3 (worst 4.3-6.6 %, over 1 % on 59 of 150). In the
  nodes (bench_runtime, one process, 30 s rows; 1 and 6 rounds three runs, 3 two, 2 one) the
  QP took p50 / p99 0.67-0.78 / 1.08-1.38 ms with 1 round, 1.06 / 1.47 with 2, 1.79-2.10 /
  2.40-3.29 with 3 and 2.42-2.62 / 3.13-3.74 with 6 on the stream scenario, and chunk -> plan
  published p99 2.66-2.84, 2.69, 4.34-5.09 and 4.39-5.54 ms (heavy scenario, whose QPs
  certify sooner: 2.32-3.79, 2.58, 3.92-4.72, 3.25-5.68 ms). So 3 rounds instead of 6 takes a
  fifth off the QP's median there; the rest of the gap to one round (~2 ms at p99) is the price
  of the 1 % target. One round instead of six changed the demo recording's
  400 Hz jerk by 0.05 % (20.58 vs 20.57 rad/s^3): the rounds buy the 1 % target, not visible
  smoothness. Measured and not taken: stopping at an absolute gap (1e-5 - 1e-4 of the
  reference's jerk) saved no rounds on the stream QPs (their 1 % is 1.5e-4 of it) and left
  1.6-3.6 % on the closed-loop ones; halving rho faster per round (0.35^k or 0.25^k instead of
  0.5^k) took the stream QPs from 4.7 to 4.1-4.3 rounds but gripper steps to 6; warm-starting
  from the box-projected unconstrained minimiser (a banded Cholesky solve) needed more rounds
  everywhere (stream QPs 4.7 -> 5.6; over 1 % after 6 rounds on 32 of 100 instead of 1).
* Every solve starts cold. Warm-starting from the previous chunk's solution, which belongs to a
  different reference and different bounds, turned a 40-iteration solve into 18x the optimal
  jerk on one instance out of 40; starting from zero never did. Same input, same answer.
* Polishing does not pay: OSQP's polish failed on 35 of 40 instances and our own active-set
  polishes (primal-dual active set, projected Newton, primal and dual active-set steps with
  range-space solves) either rarely certified an exact answer or needed 20-40 steps, because the
  iterate's active set is wrong on a few samples per joint and a wrong set on this conditioning
  moves the answer far away. So the answer is the best of OSQP's iterates, projected onto the
  box (the bounds then hold exactly) and checked: if it is not finite, or its jerk is larger
  than the reference's own, the reference is used instead (as the solution when it is at most
  1 % larger, the reference then being about optimal; as a fallback beyond that).

Velocity / acceleration limits (``solve_rate_limited``) are general linear constraints on the
differences of x_ref + eps. Measured at 50 x 7 with 2 rad/s and 20 rad/s^2 at 30 Hz on
transitions whose fastest joint peaks at 0.5-1.05x the velocity limit (most references break a
limit somewhere, by a little), at the default 20 ms budget:

* The previous method, OSQP at 1e-8 tolerances with adaptive rho and polishing, needed 2 500 -
  6 750 iterations (median 24 ms here): 47 of 60 QPs ended in fallback_time_limit.
* Then: the box path's settings with ``RATE_LIMITED_RHO_FACTOR`` (2) times its rho fit, then
  an exact repair: forward over the free rows (from the first difference that breaks a limit),
  each sample is clamped into what the box, the step limit from the previous sample and the
  second-difference limit from the two before allow, with ``REPAIR_MARGIN_RAD`` to spare for
  rounding, and the result is checked. On 96 feasible QPs: gap to piqp median 3.8e-4, worst
  5.1e-3. With the plain rho fit (40-iteration rounds): one repair 3.4x the optimal jerk
  (greedy clamping from a poor iterate); with half of it, gaps up to 2.4 %; limits tightened by
  1-5 % inside the QP (so that less repair is needed) only made the worst gaps larger. bench_qp,
  200 QPs: fallbacks 0 (before: 133), limit excess 0, median time 0.82x piqp's (before 6.8x).
* Where its p99 went (issue 13 item 3: 6.3 ms on bench_qp's limits-on row, 2.2 ms over the
  feasible QPs; target 2 ms): not set-up (every shape the timeline can pose is prepared) and not
  rho updates (20-40 us), but the QPs the limits make infeasible from their start, about one in
  four of this family. Each paid three rate-limited rounds (0.45 ms each, twice a box round:
  three constraint blocks), four failed repairs (0.1-0.45 ms each) and the box-only QP: 136
  iterations, 2.5 ms at best of 5 solves, against 0.7 ms for a feasible one. The feasible tail
  was the few whose repair failed after round 1 (three rounds, 2.5-3 ms). Now:

  - ``_rate_limits_unreachable``, before any round (40-100 us): three relaxations, each a system
    of difference constraints on a path, decided exactly by running extremes (the step limit
    on the samples in their box; the velocities, each in the range the box allows it on its
    own, with the acceleration limit between consecutive ones; the positions reachable from
    the frozen samples). They drop constraints, so they only ever prove a problem infeasible
    that is: on 1800 QPs of this family, 407 of the 408 that piqp finds infeasible, and no
    feasible one (each relaxation also caught some the others miss: 21, 132 and 25). Those go
    straight to the box-only problem: 0.6 ms instead of 2.5.
  - ``RATE_LIMITED_MAX_ROUNDS`` 1 (was 3): after a failed repair, rounds 2 and 3 rescued 1 QP in
    600 (its limits then held) and made the slowest feasible solves; at best of 3 solves per QP
    (600 QPs) p99 1.54 / 1.92 / 2.67 ms with 1 / 2 / 3 rounds. About 1 % of the feasible QPs
    are "thin corridors" (the optimum rides on the box and on the limits on consecutive
    samples, so the greedy repair with its 1e-10 margin finds no way through, even from piqp's
    optimum: 19 of 1392): their limits are dropped, as before.
  - The repair clamps joint by joint in Python floats (the same results, bit for bit, on 1800
    repairs; a failing repair 100 instead of 175 us).
  - Tried and dropped: a Farkas certificate from OSQP's dual iterate after a round (y and its
    change over a round; any y proves infeasibility when the box minimum of ``(A^T y) . x``
    exceeds y's support over the limits, per joint): 49 of 55 infeasible QPs after one round,
    53 after two, but the relaxations catch them before the first; the relaxations only after
    a failed repair (free for feasible QPs): best-of-3 p99 1.7-3.8 ms against 1.5-2.3 ms
    before the first round (600 QPs, two runs, load average 3-4).

  Side by side with the previous code (2026-12-18, load average 5-7 on the 2 cores: absolute
  times are mostly other processes' time slices). bench_qp's limits-on row, 150 QPs, three
  runs: p99 16.4 / 17.3 / 17.0 ms against 22.0 / 20.6 / 34.3 (piqp's 16.9 / 10.3 / 47.7), p99
  of each QP's best of 3 solves 3.0 / 1.3 / 9.4 against 7.7 / 8.4 / 15.4 ms, fallbacks 0, limit
  excess 0, limits dropped 39 / 36 / 44 against 38 / 35 / 43 (piqp: 37 / 35 / 41 infeasible),
  worst gap 0.4-0.5 % both. 600 QPs, three runs, best of 3: p99 1.67 / 1.50 / 1.43 ms against
  7.59 / 8.54 / 7.48, median 0.90 / 0.94 / 0.86 against 0.83 / 0.87 / 0.79 ms (the relaxations
  cost 40-100 us on every QP); first solves p99 9.7 / 9.6 / 9.0 against 13.4 / 12.1 / 12.9 ms.

* First solves (issue 13 item 3, 2026-12-18; load average about 1 unless said: one core taken
  by a mutation run at nice 15). bench_qp's limits-on "first call" p99 of 5.1-7.3 ms was the
  benchmark's own OSQP set-ups: its warm-up solved one instance per shape, which sets up only
  the rate-limited problem (or only the box one, when the relaxations reject the instance), so
  the other was set up inside a timed call, 5 times in 300 calls, and those were the 5 largest
  first-call times (4.1-7.9 ms), i.e. the p99. A node sets up both for every delay it can pose
  outside the chunk path (``Timeline.reset`` and ``tick`` call ``prepare``). Without those
  set-ups the first calls had p99 1.58 ms (median 0.98; best of 3 1.35). A stream call then
  costs an OSQP round 0.45-0.51 ms, the relaxations 0.10-0.12, the repair 0.08-0.10, the rho
  refactorisation 0.03-0.04, validation 0.05, the rest of the Python ~0.15 ms; the first call
  of a new smoother with every shape prepared, median 1.15 against 0.99 ms (60 calls; cold
  caches, no garbage collection in them). bench_qp now prepares as a node does and reports
  stream, start-up and unprepared calls (its docstring).
* The set-up itself, for a delay window the node did not predict (a set-up inside the chunk)
  and for ``prepare`` in the tick: 3.2 ms (box) and 5.8 ms (rate-limited) median, up to 7.9 /
  10.9 ms, of which OSQP's own work (scaling, ordering, factorisation) was 1.0-1.5 ms; the rest
  was scipy's kron / vstack / diags / triu chain (2-9 ms of Python) and ``osqp.OSQP()`` trying
  the CUDA and MKL backends before the builtin one (two failed imports, 0.8-0.9 ms). Now the
  matrices are built from numpy (``_kron_identity_csc``: the same CSC matrices bit for bit,
  test_qp_rate_limits), once per shape for its box and rate-limited problems
  (``_ShapeMatrices``), and the builtin algebra is named: 1.27 / 1.22 ms median (max 1.8 /
  2.3) side by side with 3.19 / 5.79 (load average 2). The rate-limited problem was already
  built and factorised once per (rows, free_from, joints, limit orders): limit values are
  OSQP bounds (vectors), so a change of them costs nothing, and switching a limit on or off
  sets up another problem once (tests).
* Not tried for lack of time: warm starts on the rate-limited path (the box path's measurement
  above argues against one from the previous chunk).
* Thin corridors, the gap target (<= 1 %): on 1200 limits-on QPs (bench_qp seeds 0-3, 300
  each) the iterate's repair failed on 13 that the relaxations pass; on 11 the reference's
  repair fails too, so their limits are dropped (more rounds would rescue 3 of them; not
  taken, see below), and 2 took the repaired reference, which keeps 5.1-5.3x the optimal
  jerk: gaps of 411 % and 429 %, the worst by far on 1800 QPs (seeds 0-5; next 0.8 %). The
  feasible set is convex and the repaired reference is in it, so the iterate pulled toward it
  by 1 - pull breaks the limits by at most pull times the iterate's excess: piqp's optimum so
  pulled and repaired left 0.01-0.02 / 0.1-0.2 / 4.7-5.8 % at pull 0.999 / 0.99 / 0.9 on the
  two; OSQP's iterate (0.25 mrad over a limit) went through only at 0.9 on one (6.0 %) and at
  0.5 on the other (104 %). So: where the best answer that meets the limits is more than
  ``RATE_REPAIR_TOLERANCE`` jerkier than the projected iterate, ``_RateCandidates.pull`` (pulls
  ``RATE_RESCUE_PULLS``, nearest first, ~0.1 ms each), and only if that stays far, up to
  ``RATE_RESCUE_ROUNDS`` more rounds, each repaired and pulled again, within the budget. Of the
  1800 QPs 5 took rescue rounds (2-5 rounds, 1.9-8.9 ms at load average 4: fewer than 1 %, so
  not in the p99), worst gap 4.6 % (the 411 % one) and 0.8 % next; rounds alone also bring the
  429 % one to 0.04 % (3 rounds), pulls alone to 6 %. Without an answer that meets the limits
  (nothing to pull toward) there are no rescue rounds: those are about 1 % of the QPs, so
  rounds for them would be the p99.
* Side by side with the code before these three changes, bench_qp ``--limits-only`` (300 QPs,
  three runs, load average 1.9-2.7 from two mutation runs): stream median 0.93-1.27 against
  0.95-1.31 ms, stream p99 in thread CPU time 1.53-1.93 against 1.35-1.91 (in wall time
  3.9-10.8 against 5.0-7.9: other processes' slices; piqp's 6.0-13.1), start-up median
  1.01-1.51 against 1.09-1.56, unprepared median 2.2-3.2 against 5.9-8.8 ms, fallbacks 0,
  limit excess 0, max gap 0.42-0.80 % against 0.51-429 %.
* The box-only answer first (review Q1, 2026-12-18). Limits that never bind made the answer
  worse: at 10x the example limits (never reached) the rate path (one round, repaired, no
  certificate) missed the 1 % target on 56 of 300 QPs (review/qp_loose_limits.py; worst 5.1 %,
  an arm at rest, ramping or holding, gripper steps) where ``solve()`` reached 0.32 %. Now
  ``solve_rate_limited`` runs the box path's rounds first; where its answer meets every limit
  (with ``REPAIR_MARGIN_RAD`` to spare, the seam included) it is the rate-limited optimum too
  (constraints the box optimum satisfies cannot change it) and is returned with its
  certificate; an uncertified round whose answer already breaks a limit ends the box rounds
  (more of them would be wasted: with all of them the limits-on CPU p99 was 1.89 / 1.98
  against 1.25 / 1.45 ms, two runs), and the rate path runs as before. Where the limits are
  unreachable the box answer is the answer without them (solved once, as before); where the
  repair fails after a cut-short box solve, the box problem is solved again in full. That
  repro: 0 of 300 over 1 % at x1.5 / x3 / x10, worst 0.32 % (the box path's own). Side by side
  with main (bench_qp ``--limits-only``, 300 QPs, seeds 0 / 1 / 2, the two interleaved in each
  run, nice 0, load average 3.6-4.2: a mutation run on one core), example limits: stream median
  1.06 / 0.97 / 0.95 against 1.14 / 1.07 / 1.02 ms (0.90-0.93x; the box answer meets the
  limits on many of them), CPU p99 2.11 / 2.37 / 2.07 against 1.88 / 1.93 / 1.78 ms (+0.2-0.45
  ms: the QPs that pay a box round before the rate path; over the 2 ms target now), max gap
  0.28 / 0.43 / 0.26 % against 0.42 / 0.51 / 0.80 %, fallbacks 0, limit excess 0, limits
  dropped the same (78 / 77 / 85). Limits at 10x (seeds 0 / 1): median 0.95 / 0.89 against
  1.09 / 1.04 ms, CPU p99 1.71 / 1.47 against 1.57 / 1.37 ms, max gap 0.12 / 0.12 % against
  0.48 / 0.51 %. Not tried for lack of time: deciding from the reference whether to try the
  box answer first (at the example limits 252-259 of 300 references break a limit, yet the box
  answer is taken on many of them).
* The set-up cache (review Q3, 2026-12-18). ``Timeline`` prepares, every tick, 4 problems per
  delay window its latencies can give (two chunk lengths, box and rate-limited); with the LRU
  bound at 32 problems, from 9 delay windows on every access of that cycle missed and every
  tick set all 36-44 problems up again (33-42 ms of CPU per tick on the smoother's thread;
  review/timeline_thrash.py, a policy slowing from 0.1 to 0.45 s: 10 ticks with 380 set-ups,
  up to 42 ms). Now the bound is ``MAX_CACHED_SHAPES`` (64) and ``reserve_shapes`` raises it:
  the timeline reserves what one tick prepares plus 64, so a tick never evicts what it
  prepares (that run: one tick with 19 set-ups, 28 ms, then none). A problem takes about 0.3
  MB resident at 50 x 7 and 0.6 MB at 100 x 8 (measured), so only a latency spread over many
  delay windows costs memory, and only for the problems it actually sets up.

* Joint by joint (review Q4 and Q2, 2026-12-18). The joints are independent (box, limits and
  jerk are per joint), but one joint whose limits no point of its box meets (a gripper step)
  dropped the limits of all of them, and the plan then tracked every joint at 0.8 v / 0.4 a
  (review/qp_one_joint_drops_all.py: of 104 such gripper-step QPs in 200, the arm joints
  alone were solvable within theirs on 46). Now ``_rate_limits_unreachable`` answers per
  joint, the rate-limited problem gets bounds that never bind for the joints without limits
  (the same box QP for them), and ``_RateCandidates`` keeps per joint the least jerky answer
  that meets its limits: the box answer where it meets them, each iterate's repair, the
  reference repaired, the pulled repairs; a joint with none loses its limits alone
  (``SmoothResult.rate_limits_dropped``; the timeline tracks only those joints) and takes the
  best box point at hand (the box answer or a projected iterate: 0.9991-1.00025x the full box
  answer's jerk, 154 QPs). Where a joint's limits are dropped up front, the others take the
  box answer repaired when that meets their limits, without a rate-limited round (that round
  on a quarter of bench_qp's limits-on QPs cost +0.35 ms at its CPU p99): on 238 such QPs
  (seeds 0-2) the kept joints' true gap to piqp's optimum for them was median 0.03 %, max
  0.49 %. The saved review instances (review/qp_big_gaps.py, now test/data): 1797 (6 joints,
  100 steps) 212 % -> 5.4 % with one rate-limited round (a budget that cuts the rescue rounds;
  before, the repaired reference for every joint where one joint's iterate repair failed) and
  3.05 % -> 0.12 % with the rescue rounds; 673 (one joint, a thin corridor) 39 % / 2.79 % either
  way (20 rescue rounds would reach 0.03 %; the pulls tried wider, nearer and repeated toward
  the new best gained nothing). A rate-limited answer's ``gap_bound`` is now its gap against
  the box-only problem's lower bound (a relaxation, so a valid bound; 0.2-3 % on partial
  drops, 39.5 % on 673's one-round answer): before it was inf. Tried and dropped: the box
  answer repaired as a candidate before every rate-limited round (it rarely certifies there:
  +2 of 300 QPs, +0.1-0.2 ms each).
* The time budget (review Q5 / F7, 2026-12-18). OSQP's ``time_limit`` counts from each of its
  solves (and a set-up in the call into the first), so every round, and each problem of a
  call, had the whole budget again, and the box re-solve after dropped limits restarted the
  clock: at a 1 ms budget calls ended at up to 1.7-2.5x the budget in CPU time (bench_qp's
  ``budget overrun`` rows). Now the first round of the box problem and the first round of
  the rate-limited one (with its repairs: the iterate's, the reference's, up to three pulled,
  0.1-0.45 ms each) keep OSQP's whole budget; everything after them starts only within the
  budget (box rounds and rescue rounds only if one like the last fits, OSQP given what is
  left, pulled repairs in rescue rounds and the final box solve only with time left). So a
  call ends by the budget plus at most: validation and relaxations (0.1-0.2 ms), one box round
  and one rate-limited round with its repairs where the budget is shorter than those (about
  1-2 ms of CPU at 50 x 7), plus, unprepared, the set-ups. Holding the budget exactly was
  measured and not taken: with the first rate-limited round also cut to what is left (40 QPs),
  CPU max at a 1 ms budget fell from 2.2 to 1.6x, but the worst gap rose from 0.35 % to 130 %
  (the repaired box answer or reference in place of the round). Measured side by side with the
  previous code (bench_qp ``--limits-only``, 300 QPs, seeds 0 / 1 / 2, load average 2.2-2.9
  from other jobs, the mutation run paused), CPU time over the budget, p99 / max: at 1 ms
  1.80 / 2.15, 1.78 / 1.86, 2.07 / 2.37 against 1.48 / 1.74, 1.54 / 2.11, 1.65 / 2.50 (calls
  past the budget 69 / 47 / 30 against 73 / 82 / 55); at 2 ms 0.90 / 1.06, 0.90 / 0.93,
  1.05 / 1.13 against 0.76 / 0.87, 0.75 / 1.06, 0.83 / 1.24: the worst case is lower on two
  seeds of three, the p99 higher (the rate-limited round that the kept joints of a partial
  drop now get). At the default 20 ms budget: stream CPU p99 1.84 / 1.90 / 2.18 against
  1.63 / 1.66 / 1.85 ms, wall p99 1.84 / 2.06 / 2.46 against 1.63 / 1.94 / 2.51, median
  0.79 / 0.91 / 0.90 against 0.75 / 0.83 / 0.83 ms, max gap 0.28 / 0.42 / 0.21 % against
  0.28 / 0.42 / 0.26 %, fallbacks 0, limit excess 0 (and in those runs 'dropped' counts the
  QPs with any joint dropped: 77 / 77 / 84 against 78 / 77 / 85).
* The limits-on p99 (issue 13 item 3, 2026-12-18 evening). Where it comes from (bench_qp's
  limits-on instances, seeds 0-2, each QP's best of 3 solves in thread CPU time, phases timed
  with perf_counter): the stream p99 is the 3rd slowest of 300 QPs, and the slowest 5-8 % are
  the QPs whose box answer breaks a limit, so that a rate-limited round follows the box round
  (61 of 900); the slowest of those are partial drops (a joint's limits dropped up front: the
  box round, the box answer's repair, the rate-limited round, the iterate's and the
  reference's repairs). Such a call took about 1.8-2.2 ms: OSQP 0.9 ms (box round 0.34 ms,
  rate-limited round 0.44-0.50 ms: 34 iterations at 8 / 11.5 us plus about 55 us of fixed cost
  per solve, the data update included) and 0.9-1.0 ms of Python, spread over about 250 numpy
  calls of 2-5 us each on (45, 7) arrays: the relaxations 0.13 ms, the certificate 0.08, each
  repair 0.06-0.15, the candidates' bookkeeping, the limit checks (5-10 per call), the bounds.
  No phase dominates, so the Python was cut by number of calls, every change leaving every
  answer bit for bit the same (checked on the 900 QPs against the previous code; answers
  differ only where the budget cuts rounds, i.e. with the machine's timing): the rate-limit
  checks take both orders from one subtraction (np.diff's wrapper was a third of a check) and
  reduce per joint only where a flat any() found an excess (``_columns_any``; the relaxations
  too); OSQP's bounds of the rate-limited problem are written in place (the wide bounds only
  where a joint is dropped); the limits are checked with two reductions (30-55 us before) and
  the box path does not check the inputs again; the candidates keep their answers with
  ``np.copyto`` (boolean column indexing cost 3x), share the repair margin, and the repair
  takes every joint's box as lists from one call; the joints without limits choose among the
  box answer and the projections ``pull`` evaluated already (their jerk not computed twice).
  Measured and not taken: warm-starting the rate-limited round from the box round's iterate
  (its x and the box rows' duals, the difference rows' at zero): at 34 iterations the worst
  gap fell (seeds 0 / 1 / 2 / 3 / 5: 0.19 / 0.29 / 0.18 / 0.83 / 0.17 % against 0.28 / 0.42 /
  0.21 / 0.85 / 0.32 %) at the same time per call; with 24 iterations (0.16 ms less on those
  QPs) 1.14 % and 1.77 % on seeds 0 and 5 (thin corridors), with 30 (0.05 ms less) 0.20 /
  0.21 % on seeds 0 / 5 but one QP more with a joint's limits dropped; not taken for lack of
  time to re-check the tests on changed answers (a way to better gaps, not to the p99).
  Skipping the box round where the reference breaks a limit by much (to go straight to the
  rate-limited round): no threshold predicts that the box answer breaks one (references over
  1.5x / 2x a limit: the box answer met the limits on 277 of 314 / 17 of 22, seeds 0-2).
  Review3's Q-b (seed 5 at 150 instances, instance 19, 1.10 %) is a thin corridor on one
  joint: its iterate's repair and the three pulls fail in the first round, a rescue round's
  repair reaches 1.026x that joint's optimum; the warm start leaves 1.09-1.10 %: not fixed.
  Side by side with main's code (bench_qp ``--limits-only``, 300 QPs, seeds 0-2, four runs
  each, load average 2-4.5 from other jobs): stream CPU p99 1.80-2.49 against 2.01-2.66 ms
  (lower in 12 of 12 runs, by 0.04-0.32 ms), median 0.81-1.18 against 0.87-1.19 ms, the same
  answers (fallbacks 0, limit excess 0, max gap 0.21-0.42 %, dropped 77-84); <= 2 ms in CPU
  time in 4 of 12 runs against 0 (README, Benchmarks: per-joint rate limits). Idle (load
  average 0.1-0.7, nine runs over seeds 0-5, the same side by side): stream p99 1.66-1.95 ms
  against 1.93-2.21, <= 2 ms in 9 of 9 runs against 3 of 9, median 0.72-0.78 against
  0.79-0.86 ms.

The iteration budget (``max_iter`` per round, ``max_rounds``) is part of the method: reaching it
is not a failure, the best iterate is accepted after the checks above, and so is an iterate
that OSQP returns at its time limit or that is finished after the wall-time budget: a checked
answer is never replaced by eps = 0 for the clock; the budget only stops further rounds (one
starts only if a round like the last fits) and the other work after each problem's first round
(see "The time budget" above). ``JerkSmoother(max_rounds=1)`` is a fixed
34-iteration budget. OSQP settings passed to ``JerkSmoother`` trade speed for
accuracy: ``max_iter=4000, check_termination=25, eps_abs=1e-7, eps_rel=1e-7`` gives a near-exact
answer (gap < 1e-8) in a median 6 ms, but up to 55 ms.
"""

from collections import OrderedDict
import ctypes
from dataclasses import dataclass
import math
import os
import signal
import time
from typing import Callable, Optional

import numpy as np
import osqp
from scipy import sparse

HISTORY_STEPS = 3  # already-executed samples before the chunk start that the jerk cost spans

# Third-difference stencil: jerk at row k is x[k+3] - 3 x[k+2] + 3 x[k+1] - x[k].
_STENCIL = np.array([-1.0, 3.0, -3.0, 1.0])

# OSQP settings that reach the speed/accuracy target (see the module docstring).
DEFAULT_OSQP_SETTINGS = {
    'verbose': False,
    'alpha': 1.8,
    'adaptive_rho': False,
    'max_iter': 34,
    # OSQP's own termination check costs about two iterations and decides nothing: the gap
    # certificate does (8 % less time per round, the same iterates).
    'check_termination': 0,
    'eps_abs': 1e-3,
    'eps_rel': 1e-3,
    'polishing': False,
    'scaling': 10,
}

# OSQP runs in rounds of max_iter iterations, continuing from its iterate, until the duality
# gap certifies the answer (see the module docstring) or the rounds or the time are used up.
# A certified relative gap of at most GAP_TARGET; the gap estimate is an upper bound.
GAP_TARGET = 0.01
# Gaps below this fraction of the reference's own jerk count as certified whatever the optimum
# (an optimum of ~0, e.g. a reference without jerk, has no meaningful relative gap).
ABSOLUTE_GAP_FRACTION = 1e-9
# Round 0 uses STIFF_JOINT_RHO_FACTOR times the rho fitted to the stiffest joint, round k > 0
# the rho fitted to the RMS stiffness times SMOOTH_MODES_RHO_FACTOR ** k (ADMM's slow smooth
# modes move faster at a smaller rho).
STIFF_JOINT_RHO_FACTOR = 2.0
SMOOTH_MODES_RHO_FACTOR = 0.5
DEFAULT_MAX_ROUNDS = 3

# rho = RHO_GAIN * stiffness ** RHO_POWER, fitted on random LiPo-like instances.
RHO_GAIN = 0.0168
RHO_POWER = 1.15
RHO_GRID_RATIO = math.sqrt(2.0)
RHO_RANGE = (1e-5, 1e2)

# An iterate up to this much (relative) jerkier than the reference means the reference is about
# optimal: eps = 0 is returned as the solution. Beyond it the solver has failed.
NO_GAIN_TOLERANCE = 0.01

# The rate-limited path: the box path's settings, a fixed number of rounds on limits tightened
# by RATE_LIMIT_MARGIN (relative), then an exact repair (see solve_rate_limited).
RATE_LIMITED_OSQP_SETTINGS = {}
RATE_LIMITED_ROUNDS = 1        # before the first repair
RATE_LIMITED_MAX_ROUNDS = 1    # more rounds after a failed repair rescued 1 QP in 600 (docstring)
RATE_LIMITED_RHO_FACTOR = 2.0  # times the box path's rho fit
# A repair that adds more than this (relative) to the iterate's jerk asks for another round
# (with RATE_LIMITED_MAX_ROUNDS 1: for the pulled repairs).
RATE_REPAIR_TOLERANCE = 0.01
# Where the iterate's repair fails or costs more, the iterate pulled toward the best answer
# that meets the limits (the repaired reference, or that costly repair) by 1 - pull is
# repaired, nearest first (module docstring).
RATE_RESCUE_PULLS = (0.999, 0.99, 0.9)
# Further rounds, only while the best answer that meets the limits is not close to the iterate
# after the pulled repairs (and the budget allows; module docstring).
RATE_RESCUE_ROUNDS = 4
RATE_LIMIT_MARGIN = 0.0
# The repair keeps this far inside every rate limit, so rounding cannot cross it.
REPAIR_MARGIN_RAD = 1e-10
# Rounding allowance of the cheap infeasibility tests (in favour of "feasible").
UNREACHABLE_TOLERANCE_RAD = 1e-12

# OSQP's linear-algebra backend, named: without it every osqp.OSQP() first tries to import the
# CUDA and MKL backends (two failed imports, a file-system search each: 0.8-0.9 ms of a 2 ms
# set-up here), and the method is measured on this one (QDLDL; the Ctrl-C flag below is its).
OSQP_ALGEBRA = 'builtin'

# OSQP problems (and shape matrices) kept set up at once, at least: a timeline's tick prepares
# 4 problems per delay window it may pose (2 chunk lengths x box and rate-limited) and raises
# the bound to what one tick prepares plus this (``JerkSmoother.reserve_shapes``), so that a
# tick never evicts what it prepares itself (module docstring: the set-up cache). About 0.3 MB
# per problem at 50 x 7, 0.6 MB at 100 x 8 (resident memory, measured).
MAX_CACHED_SHAPES = 64

# OSQP statuses whose iterate is used: converged, converged loosely, or the budget is spent.
_ACCEPTED_STATUSES = frozenset({
    osqp.SolverStatus.OSQP_SOLVED,
    osqp.SolverStatus.OSQP_SOLVED_INACCURATE,
    osqp.SolverStatus.OSQP_MAX_ITER_REACHED,
})
# The status of an answer that is used although the time budget cut the iteration short.
TIME_LIMITED_STATUS = 'solved_time_limited'

# OSQP statuses with a fallback reason of their own (any other unaccepted one: not converged).
_NAMED_FALLBACKS = {
    osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED: 'fallback_time_limit',
    osqp.SolverStatus.OSQP_SIGINT: 'fallback_interrupted',
}


def _osqp_interrupt_flag() -> Callable[[], int]:
    # OSQP's own record of a Ctrl-C caught during the last solve (exported by its extension).
    try:
        flag = ctypes.CDLL(osqp.ext_builtin.__file__).osqp_is_interrupted
    except (AttributeError, OSError):
        return lambda: 0
    flag.restype = ctypes.c_int
    flag.argtypes = []
    return flag


_osqp_is_interrupted = _osqp_interrupt_flag()


def solve_passing_on_interrupt(solver: osqp.OSQP):
    """
    Run ``solver.solve``; if OSQP took a Ctrl-C meant for the program, send it on.

    OSQP replaces the SIGINT handler while it iterates and puts the old one back at the end: a
    Ctrl-C in that window never reaches Python or rclpy, and a node whose QP was running at
    that moment (about one Ctrl-C in twenty here) kept running. OSQP stops with status
    OSQP_SIGINT when it sees the signal at an iteration, but one that arrives after the last
    check is only recorded in its flag (3 % of Ctrl-Cs during a solve in a review's test), so
    both are asked. Sending SIGINT to the process again hands it to the program's handler.
    The handler OSQP saves is one global: two solves in different threads at once would leave
    OSQP's handler installed (nothing in lipo_ros solves concurrently).
    """
    solution = solver.solve(raise_error=False)
    _pass_on_interrupt(solution.info.status_val)
    return solution


def _pass_on_interrupt(status_val) -> None:
    if status_val == osqp.SolverStatus.OSQP_SIGINT or _osqp_is_interrupted():
        os.kill(os.getpid(), signal.SIGINT)


@dataclass(frozen=True)
class SmoothResult:
    """Outcome of one ``JerkSmoother.solve`` call."""

    eps: np.ndarray          # (M, J) perturbation; exactly 0 on rows < free_from; in the box
    status: str              # 'solved' or 'fallback_<reason>'
    used_fallback: bool      # True -> eps is all zeros (q_ref is used)
    solve_time_s: float      # wall time of the whole solve() call, for metrics only
    iterations: int
    objective: float         # sum of squared third differences of x_ref + eps over all rows
    # Certified upper bound on (objective - optimum) / optimum; inf when none was computed
    # (fallbacks, a round budget used up before the bound got finite). On the rate-limited
    # path it is measured against the box-only problem's bound (a relaxation: a valid bound).
    gap_bound: float = math.inf
    # (J,) bool on 'solved_without_rate_limits': the joints whose rate limits do not hold
    # (they take the box-only answer); the others' do. None on every other status.
    rate_limits_dropped: Optional[np.ndarray] = None


def _third_differences(x: np.ndarray) -> np.ndarray:
    """Return the jerk rows x[k+3] - 3 x[k+2] + 3 x[k+1] - x[k] of x (N, J), N >= 4."""
    return x[3:] - x[:-3] + 3.0 * (x[1:-2] - x[2:-1])


def jerk_objective(x: np.ndarray) -> float:
    """Return the sum over rows and joints of the squared third differences of x (N, J)."""
    x = np.asarray(x, dtype=float)
    if x.shape[0] < 4:
        return 0.0
    jerk = _third_differences(x).ravel()
    return float(jerk @ jerk)


def _kron_identity_csc(matrix: np.ndarray, num_joints: int) -> sparse.csc_matrix:
    """
    Return ``kron(matrix, I_J)`` as a CSC matrix, built from the nonzeros of the small matrix.

    Row ``r * J + j`` and column ``c * J + j`` hold ``matrix[r, c]``: the sample-major variable
    order. scipy's kron/vstack/diags chain gave the same matrices (test_qp) but took 2-9 ms of
    a 3-11 ms set-up in Python (module docstring); this takes tens of microseconds.
    """
    num_rows, num_columns = matrix.shape
    columns, rows = np.nonzero(matrix.T)         # column-major: by column, then by row
    values = matrix[rows, columns]
    per_column = np.bincount(columns, minlength=num_columns)
    # Column c * J + j holds column c's entries, at rows r * J + j, in the same order.
    order = np.argsort(np.repeat(columns * num_joints, num_joints)
                       + np.tile(np.arange(num_joints), values.size), kind='stable')
    joint = np.tile(np.arange(num_joints), values.size)[order]
    entry = np.repeat(np.arange(values.size), num_joints)[order]
    indptr = np.zeros(num_columns * num_joints + 1, dtype=np.int64)
    np.cumsum(np.repeat(per_column, num_joints), out=indptr[1:])
    return sparse.csc_matrix((values[entry], rows[entry] * num_joints + joint, indptr),
                             shape=(num_rows * num_joints, num_columns * num_joints))


def _difference_rows(num_free: int, order: int) -> np.ndarray:
    """Return the (n, n) free-column block of the order-th differences that touch a free row."""
    # Row i is the difference ending at free sample i; its first coefficients reach back into
    # the frozen rows (their part goes into OSQP's bounds, not into this matrix).
    stencil = np.diff(np.eye(order + 1), n=order, axis=0)[0]
    block = np.zeros((num_free, num_free))
    for lag in range(order + 1):
        coefficient = stencil[order - lag]
        index = np.arange(lag, num_free)
        block[index, index - lag] = coefficient
    return block


class _ShapeMatrices:
    """The fixed matrices of one (rows, free_from, joints) shape, shared by its problems."""

    def __init__(self, num_rows: int, free_from: int, num_joints: int):
        num_free = num_rows - free_from
        # The third-difference rows that touch a free sample (row k: rows free_from - 3 + k ..
        # free_from + k of x), and their free columns: L is n x n, unit lower triangular.
        jerk_rows = np.zeros((num_free, num_rows))
        index = np.arange(num_free)
        for lag, coefficient in enumerate(_STENCIL):
            jerk_rows[index, free_from - 3 + index + lag] = coefficient
        free_block = jerk_rows[:, free_from:]
        # data_map @ x_ref stacks the linear term L^T r (n, J) on the reference jerk r (n, J).
        data_map = np.vstack([free_block.T @ jerk_rows, jerk_rows])
        # Dense is faster for small matrices, sparse (7 entries a row) for large ones.
        self.data_map = (data_map if data_map.shape[0] * num_rows <= 20000
                         else sparse.csr_matrix(data_map))
        self.num_free = num_free
        # H, for the certificate; sparse (7 diagonals) on large shapes, where a dense product
        # would start BLAS threads (a few ms on a loaded machine).
        hessian = free_block.T @ free_block
        self.free_hessian = hessian if num_free <= 64 else sparse.csr_matrix(hessian)
        # Variables in sample-major order (index i * J + j), so that OSQP's vectors are the
        # row-major (n, J) arrays as they are: no transposes per solve. OSQP takes the upper
        # triangle, and kron with I_J keeps a triangle a triangle.
        self.hessian_upper = _kron_identity_csc(np.triu(hessian), num_joints)
        self.num_joints = num_joints

    def constraints(self, orders) -> sparse.csc_matrix:
        """Return OSQP's A: the box (identity), then the differences of each order."""
        blocks = [np.eye(self.num_free)]
        blocks.extend(_difference_rows(self.num_free, order) for order in orders)
        return _kron_identity_csc(np.vstack(blocks), self.num_joints)


class _ShapeProblem:
    """One OSQP workspace for a (rows, free_from, joints) shape, plus its fixed matrices."""

    def __init__(self, matrices: _ShapeMatrices, settings: dict, orders=()):
        self.data_map = matrices.data_map
        self.num_free = matrices.num_free
        self.free_hessian = matrices.free_hessian
        size = matrices.num_free * matrices.num_joints
        self.zeros = np.zeros(size)
        self.solver = osqp.OSQP(algebra=OSQP_ALGEBRA)
        self.rho = settings.get('rho')
        constraints = matrices.constraints(orders)
        count = constraints.shape[0]
        self.solver.setup(matrices.hessian_upper, np.zeros(size), constraints,
                          -np.ones(count), np.ones(count), **settings)
        self.dual_zeros = self.zeros if count == size else np.zeros(count)
        # The extension's solver under OSQP's Python wrapper, for the per-chunk calls: the
        # wrapper's update() clamps the bounds to OSQP_INFTY (ours are finite) through module
        # lookups and its solve() copies every info field and both iterates, 0.1 ms per chunk
        # when the caches are cold (a chunk comes after tens of ms of other work). Without
        # it (another OSQP 1.x layout) the wrapper is used.
        self._core = getattr(self.solver, '_solver', None)
        self.time_limit = settings.get('time_limit', 0.0)
        self._settings = None if self._core is None else self._core.get_settings()

    def load(self, q: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> None:
        """Give OSQP one instance's data and restart its iteration from zero."""
        core = self._core
        if core is None:
            self.solver.update(q=q, l=lower, u=upper)
            self.solver.warm_start(x=self.zeros, y=self.dual_zeros)
        else:
            core.update_data_vec(q=q, l=lower, u=upper)
            core.warm_start(self.zeros, self.dual_zeros)

    def iterate(self):
        """Run OSQP on from its iterate; return (status_val, iterations, x)."""
        core = self._core
        if core is None:
            solution = solve_passing_on_interrupt(self.solver)
            return solution.info.status_val, int(solution.info.iter), solution.x
        core.solve()
        info = core.info
        _pass_on_interrupt(info.status_val)
        return info.status_val, int(info.iter), core.solution.x

    def set_time_limit(self, seconds: float) -> None:
        """Set OSQP's time limit of the next solves (a setting: no refactorisation)."""
        if seconds != self.time_limit:
            if self._core is None:
                self.solver.update_settings(time_limit=seconds)
            else:
                self._settings.time_limit = seconds
                self._core.update_settings(self._settings)
            self.time_limit = seconds

    def set_rho(self, rho: float) -> None:
        """Change OSQP's step size (a refactorisation) only when it differs from the current."""
        if rho != self.rho:
            # About two chunks in three move rho to another grid value; the wrapper's
            # update_settings doubles the cost of the refactorisation itself on a cold cache.
            if self._core is None:
                self.solver.update_settings(rho=rho)
            else:
                self._core.update_rho(rho)
            self.rho = rho


class _GapCertificate:
    """
    The best projected iterate so far and a lower bound on the optimum, per joint.

    For any point e (in the box or not) the objective F is convex, so
    ``F* >= F(e) + min over the box of grad F(e) . (z - e)``, and the minimum over a box is
    closed-form: per sample ``min(g * lower, g * upper)``. This is the Lagrangian dual of the box
    QP at the multipliers ``-grad F(e)``. The joints are independent, so each joint keeps its own
    best iterate and its own best bound over the rounds; the sum of the bounds is a bound on the
    optimum and ``best - bound`` bounds the objective gap of the answer.
    Per joint F(e) = F(0) + e . (2 L^T r + H e) (L the (n, n) jerk block of the free samples,
    H = L^T L, r the reference's jerk on the rows that touch them) and grad F = 2 (L^T r + H e):
    one small matrix product evaluates both points of a round.
    """

    def __init__(self, free_hessian: np.ndarray, linear: np.ndarray, reference_objective: float,
                 lower_free: np.ndarray, upper_free: np.ndarray):
        num_free, num_joints = linear.shape
        self._hessian = free_hessian
        self._linear = linear[:, None, :]
        # F(e) = F(0) + e . (2 L^T r + H e) per joint: F(0), the reference's jerk, cancels in
        # every comparison and only enters the relative gap.
        self._fixed = reference_objective
        self._lower, self._upper = lower_free, upper_free
        # min(g * lower, g * upper) = g * middle - |g| * half_width; middle is 0 for the usual
        # symmetric box.
        middle = 0.5 * (lower_free + upper_free)
        self._middle = middle[:, None, :] if middle.any() else None
        self._half_width = (upper_free - middle)[:, None, :]
        # Two points per round, (n, 2, J): the projection, then the raw iterate.
        self._points = np.empty((num_free, 2, num_joints))
        self.best_eps = np.zeros_like(lower_free)
        self.best_objective = np.full(num_joints, np.inf)
        self.lower_bound = np.full(num_joints, -np.inf)
        self.count = 0

    def add(self, iterate: np.ndarray) -> None:
        """Take one OSQP iterate (n, J): its projection competes, both points give bounds."""
        points = self._points
        projected = points[:, 0]
        np.minimum(np.maximum(iterate, self._lower), self._upper, out=projected)
        # The raw iterate is often the better dual point: its gradient is ADMM's.
        points[:, 1] = iterate
        shape = points.shape
        curvature = (self._hessian @ points.reshape(shape[0], -1)).reshape(shape)    # H e
        e_h_e = np.einsum('ikj,ikj->kj', points, curvature)
        objective = e_h_e + 2.0 * np.einsum('ikj,ikj->kj', points, self._linear)
        curvature += self._linear                     # half the gradient, L^T (r + L e)
        # F(e) + grad . (argmin over the box - e) = -e.He - 2 |g/2| . half_width (+ middle).
        bound = -e_h_e - 2.0 * np.einsum('ikj,ikj->kj', np.abs(curvature), self._half_width)
        if self._middle is not None:
            bound += 2.0 * np.einsum('ikj,ikj->kj', curvature, self._middle)
        lower_bound = self.lower_bound
        np.maximum(lower_bound, bound[0], out=lower_bound)
        np.maximum(lower_bound, bound[1], out=lower_bound)
        better = objective[0] < self.best_objective
        np.copyto(self.best_objective, objective[0], where=better)
        np.copyto(self.best_eps, projected, where=better)
        self.count += 1

    def objective(self) -> float:
        """Return the jerk objective over all rows of the best iterate so far."""
        return self._fixed + float(self.best_objective.sum())

    def relative_gap_bound(self, objective: float) -> float:
        """Return an upper bound on (objective - optimum) / optimum (inf if there is none)."""
        bound = self._fixed + float(self.lower_bound.sum())
        if not bound > 0.0:
            return 0.0 if objective <= bound else math.inf
        return max(objective - bound, 0.0) / bound

    def merged(self, other: Optional['_GapCertificate']) -> '_GapCertificate':
        """Return self with the better of both lower bounds per joint (the same problem)."""
        if other is not None:
            np.maximum(self.lower_bound, other.lower_bound, out=self.lower_bound)
        return self

    def certified(self, relative_gap: float, absolute_gap: float) -> bool:
        """Tell whether the best iterate is within the gap of the optimum, for sure."""
        bound = float(self.lower_bound.sum())
        gap = float(self.best_objective.sum()) - bound
        return gap <= absolute_gap or gap <= relative_gap * (self._fixed + bound)


class JerkSmoother:
    """
    The jerk QP behind one adapter: set up once per problem shape, then update and solve.

    ``time_limit_s`` bounds the wall time of a ``solve`` call (OSQP's ``time_limit`` plus a check
    of the whole call): past it the reference is used. ``max_rounds`` caps the rounds of
    ``max_iter`` iterations (they stop once the gap is certified, see ``GAP_TARGET``; 1 = a fixed
    budget). Other keyword
    arguments are OSQP settings that override ``DEFAULT_OSQP_SETTINGS``; passing ``rho`` fixes
    the step size instead of choosing it per instance.
    """

    def __init__(self, *, time_limit_s: Optional[float] = None,
                 max_rounds: int = DEFAULT_MAX_ROUNDS, **osqp_overrides):
        if time_limit_s is not None and not (math.isfinite(time_limit_s) and time_limit_s > 0):
            raise ValueError(f'time_limit_s must be a positive finite number or None, '
                             f'got {time_limit_s!r}')
        if isinstance(max_rounds, bool) or not isinstance(max_rounds, int) or max_rounds < 1:
            raise ValueError(f'max_rounds must be an integer >= 1, got {max_rounds!r}')
        self.time_limit_s = time_limit_s
        self.max_rounds = max_rounds
        self._fixed_rho = osqp_overrides.pop('rho', None)
        settings = dict(DEFAULT_OSQP_SETTINGS)
        settings.update(osqp_overrides)
        # Rounds continue from OSQP's iterate; each new problem is reset to zero explicitly.
        settings['warm_starting'] = True
        if time_limit_s is not None:
            settings['time_limit'] = float(time_limit_s)
        if self._fixed_rho is not None:
            settings['rho'] = float(self._fixed_rho)
        _check_settings(settings)
        self._settings = settings
        self._problems: 'OrderedDict[tuple, _ShapeProblem]' = OrderedDict()
        self._shape_matrices: 'OrderedDict[tuple, _ShapeMatrices]' = OrderedDict()
        self._cache_capacity = MAX_CACHED_SHAPES

    def reserve_shapes(self, count: int) -> None:
        """
        Keep at least ``count`` problems set up at once (the least recently used go beyond).

        A caller that prepares N problems in a cycle reserves N (plus what it solves besides):
        an LRU smaller than the cycle misses on every access and sets every problem up again.
        The bound only grows; memory is used only by problems actually set up.
        """
        self._cache_capacity = max(self._cache_capacity, int(count))

    def prepare(self, num_rows: int, free_from: int, num_joints: int,
                rate_limit_orders=()) -> None:
        """
        Set up the OSQP workspace for a shape ahead of time (the first solve pays otherwise).

        ``rate_limit_orders`` (1 = step limits, 2 = second differences) also sets up the
        rate-limited problem with those limits: its set-up takes several ms, and OSQP counts a
        set-up into the first solve's time limit. A shape with nothing to solve (no free row,
        no joint) needs nothing and is ignored.
        """
        if free_from < HISTORY_STEPS:
            raise ValueError(f'cannot prepare free_from={free_from}: the {HISTORY_STEPS} history '
                             f'rows are always frozen')
        if num_rows - free_from > 0 and num_joints > 0 and num_rows >= 4:
            self._problem(int(num_rows), int(free_from), int(num_joints))
            orders = tuple(sorted({int(order) for order in rate_limit_orders}))
            if not set(orders) <= {1, 2}:
                raise ValueError(f'rate_limit_orders must be 1 and/or 2, got {rate_limit_orders}')
            if orders:
                self._rate_problem(int(num_rows), int(free_from), int(num_joints), orders)

    def solve(self, x_ref: np.ndarray, free_from: int, eps_lower: np.ndarray,
              eps_upper: np.ndarray) -> SmoothResult:
        """
        Return the perturbation of x_ref (M, J) with the least jerk inside the box.

        Rows ``< free_from`` are frozen (eps = 0); rows from ``free_from`` on satisfy
        ``eps_lower <= eps <= eps_upper`` exactly. Raises ValueError for inconsistent input
        (shapes, NaN/inf, ``free_from`` out of range, a box that does not contain 0); a solver
        problem never raises, it returns eps = 0 with a ``fallback_<reason>`` status.
        """
        return self._solve_box(x_ref, free_from, eps_lower, eps_upper)[0]

    def _solve_box(self, x_ref, free_from, eps_lower, eps_upper, keep_going=None, start=None,
                   checked=False):
        """
        Solve the box-only problem (``solve``): return the result and its ``_GapCertificate``.

        After each uncertified round ``keep_going`` gets the best projected eps so far (N, J);
        False stops the rounds there (the answer is then the best iterate, as at the budget).
        ``start`` is when the time budget started (default: now). The certificate is None
        where there was nothing to certify or no round ran. ``checked``: the arrays come from
        ``_validated`` already (``solve_rate_limited``), so they are not checked again.
        """
        start = time.perf_counter() if start is None else start
        if checked:
            lower, upper = eps_lower, eps_upper
        else:
            x_ref, lower, upper = _validated(x_ref, free_from, eps_lower, eps_upper)
        free_from = int(free_from)
        num_rows, num_joints = x_ref.shape
        num_free = num_rows - free_from
        eps = np.zeros((num_rows, num_joints))
        if num_free == 0 or num_joints == 0 or num_rows < 4:
            return self._result(start, eps, 'solved', 0, jerk_objective(x_ref), 0.0), None
        lower_free = lower[free_from:]
        upper_free = upper[free_from:]
        width = upper_free - lower_free
        joint_width_squared = np.einsum('ij,ij->j', width, width)
        # Half-widths' RMS: scaling eps by it leaves ADMM's iterates unchanged but gives OSQP's
        # absolute tolerances the same meaning for any bound size.
        half_width = 0.5 * math.sqrt(float(joint_width_squared.sum()) / width.size)
        if half_width == 0.0:
            return self._result(start, eps, 'solved', 0, jerk_objective(x_ref), 0.0), None
        scale = 1.0 / half_width

        try:
            problem = self._problem(num_rows, free_from, num_joints)
            data = problem.data_map @ x_ref
            round_rho = self._round_rho_schedule(data[num_free:], joint_width_squared)
            problem.set_rho(round_rho(0))
            problem.load(data[:num_free].ravel() * scale, lower_free.ravel() * scale,
                         upper_free.ravel() * scale)
        except Exception:  # OSQP raises several types; none may escape into a control loop
            return self._fallback(start, x_ref, 'fallback_solver_error', 0), None

        reference_objective = jerk_objective(x_ref)
        certificate = _GapCertificate(problem.free_hessian, data[:num_free], reference_objective,
                                      lower_free, upper_free)
        iterations = 0
        stop_reason = None      # why iterating ended before an answer was certified
        for round_index in range(self.max_rounds):
            round_start = time.perf_counter()
            try:
                if round_index > 0:
                    problem.set_rho(round_rho(round_index))
                # The first round has OSQP's whole budget (OSQP counts from its solve, and a
                # set-up in this call into it), later ones what is left of the call's.
                if not self._limit_osqp_time(problem, start, round_index == 0):
                    stop_reason = 'fallback_time_limit'
                    break
                status, round_iterations, x = problem.iterate()
            except Exception:  # as above
                stop_reason = 'fallback_solver_error'
                break
            iterations += round_iterations
            if status == osqp.SolverStatus.OSQP_SIGINT:
                # The program is being stopped: no answer, whatever is at hand.
                return self._fallback(start, x_ref, 'fallback_interrupted', iterations), None
            time_limited = status == osqp.SolverStatus.OSQP_TIME_LIMIT_REACHED
            if not (status in _ACCEPTED_STATUSES or time_limited):
                stop_reason = 'fallback_not_converged'
                break
            if x is None or x.size != num_free * num_joints or not math.isfinite(float(x.sum())):
                stop_reason = 'fallback_nonfinite'
                break
            # The iterate is kept even when OSQP ran out of time: projected and checked below,
            # a finished answer is never thrown away for the clock.
            certificate.add(x.reshape(num_free, num_joints) * half_width)
            if time_limited:
                stop_reason = 'fallback_time_limit'
                break
            if certificate.certified(GAP_TARGET, ABSOLUTE_GAP_FRACTION * reference_objective):
                break
            if keep_going is not None:
                eps[free_from:] = certificate.best_eps
                if not keep_going(eps):
                    break
            # Another round only if it fits in the budget (rounds take about the same time).
            if self.time_limit_s is not None and (
                    2.0 * time.perf_counter() - round_start - start > self.time_limit_s):
                break

        if not certificate.count:
            return self._fallback(start, x_ref, stop_reason or 'fallback_not_converged',
                                  iterations), None
        eps[free_from:] = certificate.best_eps
        objective = certificate.objective()
        if not objective <= reference_objective:
            if not objective <= reference_objective * (1.0 + NO_GAIN_TOLERANCE):
                # Only an iterate far from converged is clearly jerkier than doing nothing.
                return self._fallback(start, x_ref, stop_reason or 'fallback_no_improvement',
                                      iterations), certificate
            # The reference is already (nearly) optimal, e.g. when the box only lets eps move
            # the wrong way; the iterate stopped short of it. Zero is the better answer.
            eps[free_from:] = 0.0
            objective = reference_objective
        status = 'solved'
        if stop_reason == 'fallback_time_limit':
            if not objective < reference_objective:
                # The budget ran out before anything was gained: say so (counted as a
                # fallback), rather than call the reference a solution.
                return self._fallback(start, x_ref, stop_reason, iterations), certificate
            # Used (never thrown away for the clock), and reported as cut short.
            status = TIME_LIMITED_STATUS
        return self._result(start, eps, status, iterations, objective,
                            certificate.relative_gap_bound(objective)), certificate

    def _round_rho_schedule(self, reference_jerk: np.ndarray,
                            joint_width_squared: np.ndarray) -> Callable[[int], float]:
        """
        Return rho per round: twice the stiffest joint's fit, then the RMS fit halved per round.

        ``reference_jerk`` (n, J) is the reference's jerk on the rows that touch a free sample,
        ``joint_width_squared`` (J,) the sums of the squared box widths per joint. Stiffness is
        the RMS jerk over the RMS half-width: ``2 sqrt(sum r^2 / sum width^2)``.
        """
        if self._fixed_rho is not None:
            fixed = float(self._fixed_rho)
            return lambda round_index: fixed
        joint_jerk_squared = np.einsum('ij,ij->j', reference_jerk, reference_jerk)
        ratio = np.divide(joint_jerk_squared, joint_width_squared,
                          out=np.zeros_like(joint_jerk_squared), where=joint_width_squared > 0.0)
        first = min(_rho_for(2.0 * math.sqrt(float(ratio.max()))) * STIFF_JOINT_RHO_FACTOR,
                    RHO_RANGE[1])
        overall_stiffness = 2.0 * math.sqrt(float(joint_jerk_squared.sum())
                                            / float(joint_width_squared.sum()))

        def rho(round_index: int) -> float:
            if round_index == 0:
                return first
            return max(_rho_for(overall_stiffness) * SMOOTH_MODES_RHO_FACTOR ** round_index,
                       RHO_RANGE[0])
        return rho

    def solve_rate_limited(self, x_ref: np.ndarray, free_from: int, eps_lower: np.ndarray,
                           eps_upper: np.ndarray, max_step_change=None,
                           max_second_difference=None) -> SmoothResult:
        """
        Solve with joint velocity / acceleration limits inside the QP (the paper's future work).

        ``max_step_change`` (J,) bounds |x[i+1] - x[i]| (velocity limit * dt) and
        ``max_second_difference`` (J,) bounds |x[i+1] - 2 x[i] + x[i-1]| (acceleration limit *
        dt**2) on every difference that touches a free row, including the first ones, which
        reach back into the frozen rows (the seam). Both hold exactly on a 'solved' answer, as
        do the bounds on eps: OSQP's near-feasible answer (the box path's settings, one round of
        34 iterations) goes through ``_repair_joints`` and is checked; where that repair
        fails or costs much, repairs of the iterate pulled toward the best answer that meets
        the limits, and rescue rounds (``_RateCandidates``; see the module docstring). The
        joints are independent: each joint's answer is the least jerky of its candidates that
        meets its limits (the iterates' repairs, the box answer and the reference repaired).
        ValueError for a limit that is negative or not finite. A joint for which no candidate
        meets its limits (the reference or the frozen samples break them by more than the box
        can fix; ``_rate_limits_unreachable`` proves most such joints before the round) takes
        the best box-only point at hand instead (the box answer or a projected iterate): the
        status then says ``solved_without_rate_limits`` and ``rate_limits_dropped`` names
        those joints; the bounds on eps still hold everywhere, and the other joints keep their
        rate limits (where joints are dropped before the round, the others take the box answer
        repaired when that meets their limits, without a rate-limited round). The time budget
        bounds what starts after each problem's first round (module docstring: the time
        budget). The box-only problem is solved first in
        any case: where its answer meets the limits it is the answer (with its ``gap_bound``);
        ``iterations`` counts its rounds and the rate-limited ones. ``gap_bound`` of a
        rate-limited answer is measured against the box-only problem's lower bound, which is a
        lower bound for the rate-limited optimum too.
        """
        start = time.perf_counter()
        x_ref, lower, upper = _validated(x_ref, free_from, eps_lower, eps_upper)
        free_from = int(free_from)
        num_rows, num_joints = x_ref.shape
        num_free = num_rows - free_from
        limits = _validated_limits(num_joints, max_step_change, max_second_difference)
        if num_free == 0 or num_joints == 0 or num_rows < 4 or not limits:
            return self.solve(x_ref, free_from, lower, upper)
        lower_free, upper_free = lower[free_from:], upper[free_from:]
        width = upper_free - lower_free
        half_width = 0.5 * math.sqrt(float(np.vdot(width, width)) / width.size)
        # No repair can succeed on a joint where a relaxation of its problem has no solution:
        # that joint loses its limits at once; the joints are independent, so the others keep
        # theirs (review Q4; see the module docstring).
        dropped = _rate_limits_unreachable(x_ref, free_from, lower_free, upper_free, limits)
        kept_limits = ({order: np.where(dropped, np.inf, limit) for order, limit in limits.items()}
                       if dropped.any() else limits)
        # The box-only optimum first: where it meets the limits it is the rate-limited optimum
        # too (constraints it satisfies cannot change it), with the box path's certificate;
        # the rate path's round and repair left up to 5 % there (module docstring). Joints
        # without limits take it as it is.
        # Checked with the repair's margin, so that rounding in x_ref + eps cannot cross a limit.
        room = _repair_room(kept_limits)
        cut_short = []

        def meets_limits(box_eps):
            # Where an uncertified round's answer already breaks the limits, more box rounds
            # are wasted on the rate-limited path (module docstring: CPU p99).
            if _rate_excess_joints(x_ref + box_eps, free_from, kept_limits, room).any():
                cut_short.append(True)
                return False
            return True

        box, box_certificate = self._solve_box(x_ref, free_from, lower, upper,
                                               None if dropped.all() else meets_limits, start,
                                               checked=True)
        box_excess = _rate_excess_joints(x_ref + box.eps, free_from, kept_limits, room)
        if dropped.all() or (box.status == 'solved' and not box_excess.any()):
            if box.used_fallback:
                return box
            return self._rate_result(start, box.eps, dropped, box.iterations, box.objective,
                                     box.gap_bound)
        iterations = box.iterations
        kept = ~dropped
        candidates = _RateCandidates(x_ref, free_from, lower_free, upper_free, kept_limits, room)
        # The box answer's joints that already meet their limits are candidates as they are.
        # A joint without limits takes the least jerky box point at hand: the box answer or a
        # projected iterate of the rate-limited problem, whose bounds do not bind on it (the
        # same box QP for that joint: no second box solve for it; its plan is tracked within
        # the limits downstream anyway).
        iterates = []       # (n, J) each; the joints without limits choose among them
        box_jerk = None
        if not box.used_fallback:
            box_jerk = _joint_jerk(x_ref + box.eps)
            candidates.take(box.eps, kept & ~box_excess, box_jerk)
            # With a joint's limits dropped up front, the other joints take the box answer
            # repaired where that meets their limits: no rate-limited round (its cost on a
            # quarter of bench_qp's limits-on QPs was the p99; the answer is reported without
            # a certified 1 %, with its gap_bound against the box-only bound; module
            # docstring).
            if (dropped.any() and box_certificate is not None
                    and (candidates.repair(box.eps[free_from:], kept & box_excess)
                         | ~box_excess | dropped).all()):
                eps = candidates.eps.copy()
                eps[:, dropped] = box.eps[:, dropped]
                objective = jerk_objective(x_ref + eps)
                return self._rate_result(start, eps, dropped, iterations, objective,
                                         box_certificate.relative_gap_bound(objective))
        reference_repaired = ran = False
        if half_width > 0.0:
            scale = 1.0 / half_width
            # OSQP's bounds, one (n, J) block per constraint block, written in place (the
            # list-and-concatenate version took 0.1 ms of the p99 calls; module docstring).
            size = num_free * num_joints
            lows = np.empty((1 + len(limits)) * size)
            highs = np.empty_like(lows)
            np.multiply(lower_free.ravel(), scale, out=lows[:size])
            np.multiply(upper_free.ravel(), scale, out=highs[:size])
            reach = (np.maximum(-lower_free, upper_free).max(axis=0) if dropped.any()
                     else None)
            for block, (order, reference) in enumerate(
                    _rate_differences(x_ref, free_from, sorted(limits)), 1):
                tight = limits[order] * (1.0 - RATE_LIMIT_MARGIN)
                if reach is not None:
                    # Joints without limits get bounds that no point of the box reaches.
                    wide = np.abs(reference).max(axis=0) + 1.0 + 2.0 ** order * reach
                    # OSQP's answer is only near-feasible: a slightly tighter QP leaves the
                    # exact repair below less to do.
                    tight = np.where(dropped, wide, tight)
                low = lows[block * size:(block + 1) * size].reshape(num_free, num_joints)
                high = highs[block * size:(block + 1) * size].reshape(num_free, num_joints)
                np.multiply(np.subtract(-tight, reference, out=low), scale, out=low)
                np.multiply(np.subtract(tight, reference, out=high), scale, out=high)
            try:
                problem = self._rate_problem(num_rows, free_from, num_joints,
                                             tuple(sorted(limits)))
                data = problem.data_map @ x_ref
                reference_jerk = data[num_free:]
                problem.set_rho(RATE_LIMITED_RHO_FACTOR * _rho_for(
                    math.sqrt(float(np.vdot(reference_jerk, reference_jerk))
                              / reference_jerk.size) * scale))
                problem.load(data[:num_free].ravel() * scale, lows, highs)
                for round_index in range(RATE_LIMITED_MAX_ROUNDS + RATE_RESCUE_ROUNDS):
                    round_start = time.perf_counter()
                    # The first round has OSQP's whole budget, as the box path's first (what
                    # it buys: the answer's quality; module docstring: the time budget), a
                    # rescue round only what is left.
                    if not self._limit_osqp_time(problem, start, round_index == 0):
                        break       # the budget is used up: the candidates at hand
                    status, round_iterations, x = problem.iterate()
                    iterations += round_iterations
                    if status == osqp.SolverStatus.OSQP_SIGINT:
                        return self._fallback(start, x_ref, 'fallback_interrupted', iterations)
                    if x is None or not math.isfinite(float(x.sum())):
                        break
                    ran = True
                    accepted = status in _ACCEPTED_STATUSES
                    # The limits hold exactly only after the repair. It is kept when it costs
                    # little jerk over the iterate (itself about optimal, a little outside the
                    # limits); otherwise pulled repairs, then the next iterate.
                    iterate = x.reshape(num_free, num_joints) * half_width
                    candidates.repair(iterate, kept)
                    iterates.append(iterate)
                    if not reference_repaired and (kept & ~candidates.found).any():
                        # The reference repaired: the anchor of the pulled repairs for the
                        # joints whose iterate's repair failed.
                        reference_repaired = True
                        candidates.repair(np.zeros_like(iterate), kept & ~candidates.found)
                    anchored = kept & candidates.found
                    if not anchored.any():
                        # Nothing meets the limits to pull toward: no rescue rounds.
                        if round_index + 1 >= RATE_LIMITED_MAX_ROUNDS:
                            break
                    elif candidates.pull(iterate, anchored, lambda: round_index == 0
                                         or self._time_left(start, 1.0)):
                        break
                    if not accepted:
                        break
                    if self.time_limit_s is not None and (
                            2.0 * time.perf_counter() - round_start - start > self.time_limit_s):
                        break
            except Exception:  # as in solve(): nothing may escape into a control loop
                pass            # (every candidate kept so far was checked)
        # Where the QP gave nothing usable for a joint (or no round ran): the box answer
        # repaired, then the reference itself.
        if not ran and not box.used_fallback and (kept & ~candidates.found).any():
            candidates.repair(box.eps[free_from:], kept & ~candidates.found)
        if not reference_repaired and (kept & ~candidates.found).any():
            candidates.repair(np.zeros((num_free, num_joints)), kept & ~candidates.found)
        dropped = dropped | (kept & ~candidates.found)
        eps = candidates.eps
        if dropped.any():
            # No point meets the box and a joint's limits from this start (its frozen samples
            # or its reference break them by more than the box can fix): that joint's limits
            # are dropped, and it takes the best box point at hand.
            every_joint = np.ones(num_joints, dtype=bool)
            unlimited = _RateCandidates(x_ref, free_from, lower_free, upper_free, {})
            unlimited.take(box.eps, every_joint, box_jerk)
            projections = {id(iterate): (projected, jerk)
                           for iterate, projected, jerk in candidates.projections}
            for iterate in iterates:
                if id(iterate) in projections:
                    # The projection pull() evaluated: the same point, the same jerk.
                    projected, jerk = projections[id(iterate)]
                    point = np.zeros_like(x_ref)
                    point[free_from:] = projected
                    unlimited.take(point, every_joint, jerk)
                else:
                    unlimited.repair(iterate, every_joint)      # (projected onto the box)
            if dropped.all() and cut_short and self._time_left(start, 1.0):
                # No joint kept its limits: the box-only answer with all its rounds (within
                # what is left of the budget), as where they are dropped up front.
                full, full_certificate = self._solve_box(x_ref, free_from, lower, upper,
                                                         None, start, checked=True)
                if not full.used_fallback or box.used_fallback:
                    # Its rounds replace the cut-short ones in the count (the same problem).
                    iterations += full.iterations - box.iterations
                    box = full
                    unlimited.take(box.eps, dropped)
                if full_certificate is not None:
                    box_certificate = full_certificate.merged(box_certificate)
            if box.used_fallback and dropped.all():
                return self._result(start, box.eps, box.status, iterations, box.objective)
            eps[:, dropped] = unlimited.eps[:, dropped]
        objective = jerk_objective(x_ref + eps)
        gap_bound = (math.inf if box_certificate is None
                     else box_certificate.relative_gap_bound(objective))
        return self._rate_result(start, eps, dropped, iterations, objective, gap_bound)

    def _rate_result(self, start, eps, dropped, iterations, objective, gap_bound):
        """Return a rate-limited answer: 'solved', or without the limits of ``dropped`` (J,)."""
        if not dropped.any():
            return self._result(start, eps, 'solved', iterations, objective, gap_bound)
        return SmoothResult(eps=eps, status='solved_without_rate_limits', used_fallback=False,
                            solve_time_s=time.perf_counter() - start, iterations=iterations,
                            objective=objective, gap_bound=gap_bound,
                            rate_limits_dropped=dropped.copy())

    def _limit_osqp_time(self, problem: '_ShapeProblem', start: float,
                         whole: bool = False) -> bool:
        """
        Give OSQP what is left of the call's time budget (or all of it); False if none is left.

        OSQP's own ``time_limit`` counts from each solve (and a set-up into the first), so
        without this each round, and each problem of the call, had the whole budget again
        (module docstring: the time budget).
        """
        if self.time_limit_s is None:
            return True
        left = self.time_limit_s
        if not whole:
            left -= time.perf_counter() - start
            if left <= 0.0:
                return False
        problem.set_time_limit(left)
        return True

    def _rate_problem(self, num_rows, free_from, num_joints, orders) -> '_ShapeProblem':
        """Set up (once per shape and limit orders) the rate-limited OSQP problem."""
        def set_up():
            settings = dict(self._settings)
            settings.update(RATE_LIMITED_OSQP_SETTINGS)
            return _ShapeProblem(self._matrices(num_rows, free_from, num_joints), settings,
                                 orders)
        return self._cached(self._problems, ('rate', num_rows, free_from, num_joints, orders),
                            set_up)

    def _cached(self, cache, key, make):
        """Return ``cache[key]``, made by ``make()`` if missing; least recently used go first."""
        value = cache.get(key)
        if value is None:
            value = cache[key] = make()
            if len(cache) > self._cache_capacity:
                cache.popitem(last=False)
        else:
            cache.move_to_end(key)
        return value

    def _matrices(self, num_rows: int, free_from: int, num_joints: int) -> _ShapeMatrices:
        """Return the fixed matrices of a shape (built once for its box and rate problems)."""
        return self._cached(self._shape_matrices, (num_rows, free_from, num_joints),
                            lambda: _ShapeMatrices(num_rows, free_from, num_joints))

    def _time_left(self, start: float, fraction: float) -> bool:
        """Tell whether less than ``fraction`` of the time budget has been used."""
        return (self.time_limit_s is None
                or time.perf_counter() - start <= fraction * self.time_limit_s)

    def _problem(self, num_rows: int, free_from: int, num_joints: int) -> _ShapeProblem:
        return self._cached(self._problems, (num_rows, free_from, num_joints),
                            lambda: _ShapeProblem(self._matrices(num_rows, free_from, num_joints),
                                                  self._settings))

    @staticmethod
    def _result(start, eps, status, iterations, objective, gap_bound=math.inf) -> SmoothResult:
        return SmoothResult(eps=eps, status=status, used_fallback=status.startswith('fallback'),
                            solve_time_s=time.perf_counter() - start, iterations=iterations,
                            objective=objective, gap_bound=gap_bound)

    def _fallback(self, start, x_ref, status, iterations) -> SmoothResult:
        return self._result(start, np.zeros(x_ref.shape), status, iterations,
                            jerk_objective(x_ref))


def _validated_limits(num_joints, max_step_change, max_second_difference) -> dict:
    """Return {difference order: (J,) limit} for the limits given; ValueError if invalid."""
    limits = {}
    for order, name, limit in ((1, 'max_step_change', max_step_change),
                               (2, 'max_second_difference', max_second_difference)):
        if limit is None:
            continue
        limit = np.asarray(limit, dtype=float)
        if limit.shape != (num_joints,):
            limit = np.broadcast_to(limit, (num_joints,))
        # min() and max() are NaN where an element is, and NaN fails both comparisons: two
        # reductions instead of broadcast_to, isfinite and two all() (30-55 us a call).
        if limit.size and not (float(limit.min()) >= 0.0 and float(limit.max()) < math.inf):
            raise ValueError(f'{name} must be finite and >= 0, got {limit}')
        limits[order] = limit
    return limits


def _rate_limits_unreachable(x_ref, free_from, lower_free, upper_free, limits) -> np.ndarray:
    """
    Return (J,) bool: where cheap relaxations already prove that no point meets the limits.

    They drop constraints, so they only ever say True for a joint whose problem (the joints
    are independent) has no solution. Each is a system of difference constraints on a path
    (``_pairwise_unreachable``, exact for it): the samples in their box with the step limit
    (the last frozen sample included); the velocities (first differences), each in the range
    the box and the step limit allow it on its own, with the second-difference limit between
    consecutive ones (the frozen velocity first); and the positions reachable from the frozen
    samples when the velocity after j steps is within ``v_0 +- j a`` and the step limit (the
    box on the samples in between left out).
    """
    step, second = limits.get(1), limits.get(2)
    num_joints = x_ref.shape[1]
    last = x_ref[free_from - 1]
    # Columns: the positions' range, then (with a second-difference limit) the velocities'.
    width = num_joints if second is None else 2 * num_joints
    low = np.empty((x_ref.shape[0] - free_from + 1, width))
    high = np.empty_like(low)
    position_low, position_high = low[:, :num_joints], high[:, :num_joints]
    position_low[0] = position_high[0] = last
    np.add(x_ref[free_from:], lower_free, out=position_low[1:])
    np.add(x_ref[free_from:], upper_free, out=position_high[1:])
    if second is None:
        return _pairwise_unreachable(low, high, step)
    speed = np.inf if step is None else step
    velocity = last - x_ref[free_from - 2]
    velocity_low, velocity_high = low[:, num_joints:], high[:, num_joints:]
    velocity_low[0] = velocity_high[0] = velocity
    np.maximum(position_low[1:] - position_high[:-1], -speed, out=velocity_low[1:])
    np.minimum(position_high[1:] - position_low[:-1], speed, out=velocity_high[1:])
    # Reachable from the frozen samples: the velocity j steps on is within v_0 +- j a.
    growth = np.arange(1.0, low.shape[0])[:, None] * second
    tolerance = UNREACHABLE_TOLERANCE_RAD
    unreachable = (_columns_any(position_low[1:] - last
                                > np.minimum(velocity + growth, speed).cumsum(axis=0) + tolerance)
                   | _columns_any(position_high[1:] - last
                                  < np.maximum(velocity - growth, -speed).cumsum(axis=0)
                                  - tolerance))
    if step is None:
        return unreachable | _pairwise_unreachable(velocity_low, velocity_high, second)
    pairwise = _pairwise_unreachable(low, high, np.concatenate([step, second]))
    return unreachable | pairwise[:num_joints] | pairwise[num_joints:]


def _pairwise_unreachable(low, high, step) -> np.ndarray:
    """
    Tell per column whether no sequence with low <= y_k <= high, |y_k - y_(k-1)| <= step exists.

    A system of difference constraints on a path: feasible exactly when ``low_k - high_i <= (k
    - i) step`` and ``low_i - high_k <= (k - i) step`` for all i < k (running extremes). An
    empty interval (low > high) is caught as the pair i = k.
    """
    tolerance = UNREACHABLE_TOLERANCE_RAD
    reach = np.arange(float(low.shape[0]))[:, None] * step
    lowest_high = np.minimum.accumulate(high - reach, axis=0)
    highest_low = np.maximum.accumulate(low + reach, axis=0)
    return (_columns_any(low - reach > lowest_high + tolerance)
            | _columns_any(high + reach < highest_low - tolerance))


def _columns_any(mask: np.ndarray) -> np.ndarray:
    """Return ``mask.any(axis=0)``, a flat any() first (half the cost where all is False)."""
    if mask.any():
        return mask.any(axis=0)
    return np.zeros(mask.shape[1], dtype=bool)


def _rate_differences(positions, free_from, limits):
    """
    Yield (order, differences of that order ending at rows free_from ..) for ``limits``.

    The same floats as ``np.diff`` (x[1:] - x[:-1], twice for the second order), from one
    subtraction for both orders: np.diff's Python wrapper was a third of the check's cost,
    and the check runs 5-10 times per call (module docstring: the limits-on p99).
    """
    first = positions[free_from - 1:] - positions[free_from - 2:-1]
    for order in limits:
        yield order, first[1:] if order == 1 else first[1:] - first[:-1]


def _rate_excess_rows(positions, free_from, limits, room):
    """Return a (rows, J) mask: differences ending at that row exceed ``room`` (per order)."""
    num_rows, num_joints = positions.shape
    over = np.zeros((num_rows, num_joints), dtype=bool)
    tail = over[free_from:]
    for order, differences in _rate_differences(positions, free_from, limits):
        tail |= np.abs(differences) > room[order]
    return over


def _rate_excess_joints(positions, free_from, limits, room) -> np.ndarray:
    """Return (J,) bool: ``_rate_excess_rows(...).any(axis=0)`` without the (rows, J) mask."""
    over = np.zeros(positions.shape[1], dtype=bool)
    for order, differences in _rate_differences(positions, free_from, limits):
        # Most checks pass: one flat any() then, the per-joint reduction only on an excess.
        over |= _columns_any(np.abs(differences) > room[order])
    return over


def _repair_rate_limits(x_ref, free_from, eps_free, lower_free, upper_free, limits):
    """Return ``_repair_joints``' eps where every joint meets its limits, else None."""
    eps, ok = _repair_joints(x_ref, free_from, eps_free, lower_free, upper_free, limits)
    return eps if ok.all() else None


def _repair_joints(x_ref, free_from, eps_free, lower_free, upper_free, limits, joints=None,
                   room=None):
    """
    Return (eps (N, J) near ``eps_free``, ok (J,)): ok where eps meets the box and the limits.

    From the first difference that breaks a limit, each sample of a joint in ``joints`` (a
    (J,) mask; default all) is clamped into the interval that the box, the step limit from
    the previous sample and the second-difference limit from the two before allow (joint by
    joint: they are independent); samples that already fit are left as they are, so the sweep
    ends two unchanged rows after the last violation. The limits are met with a margin of
    ``REPAIR_MARGIN_RAD`` so that rounding in ``x_ref + eps`` cannot cross them; the result is
    checked as the tests check it. A joint where some interval is empty (greedy clamping found
    no way through) keeps ``eps_free`` projected onto the box, and its ok is False. ``room``
    is ``_repair_room(limits)`` where the caller has it already.
    """
    eps = np.zeros_like(x_ref)
    eps[free_from:] = np.minimum(np.maximum(eps_free, lower_free), upper_free)
    if not limits:      # the projection alone (the joints without limits)
        return eps, np.ones(x_ref.shape[1], dtype=bool)
    if room is None:
        room = _repair_room(limits)
    positions = x_ref + eps
    over = _rate_excess_rows(positions, free_from, limits, room)
    repaired = over.any(axis=0)
    if joints is not None:
        repaired &= joints
    step, second = room.get(1), room.get(2)
    failed = np.zeros(x_ref.shape[1], dtype=bool)
    if repaired.any():
        # The box in positions, for every joint at once (three numpy calls per repaired
        # joint fewer; module docstring: the limits-on p99).
        low_box = (x_ref[free_from:] + lower_free).T
        high_box = (x_ref[free_from:] + upper_free).T
        for joint in np.flatnonzero(repaired):
            # One joint at a time in Python floats: a few tens of rows, where numpy's
            # per-call cost on 7-element rows made a repair 0.1-0.45 ms.
            failed[joint] = not _repair_joint(
                x_ref, free_from, eps, joint, np.flatnonzero(over[:, joint]), lower_free,
                upper_free, None if step is None else float(step[joint]),
                None if second is None else float(second[joint]),
                (positions[:, joint].tolist(), low_box[joint].tolist(),
                 high_box[joint].tolist()))
    ok = ~failed & ~_rate_excess_joints(x_ref + eps, free_from, limits, limits)
    return eps, ok


def _repair_room(limits) -> dict:
    """Return the limits less ``REPAIR_MARGIN_RAD`` (not below 0): what a repair aims for."""
    return {order: np.maximum(limit - REPAIR_MARGIN_RAD, 0.0) for order, limit in limits.items()}


def _repair_joint(x_ref, free_from, eps, joint, rows, lower_free, upper_free, joint_step,
                  joint_second, lists) -> bool:
    """
    Clamp one joint of eps in place from its excess ``rows`` on (``_repair_joints``).

    False, and eps left as it was, where some interval is empty. ``lists``: the joint's
    positions (x_ref + eps, all rows) and its box in positions (free rows), as Python lists.
    """
    num_rows = x_ref.shape[0]
    x, low_box, high_box = lists
    last_violation = int(rows[-1])
    unchanged = 0
    for row in range(int(rows[0]), num_rows):
        if row > last_violation and unchanged >= 2:
            break
        low = low_box[row - free_from]
        high = high_box[row - free_from]
        if joint_step is not None:
            previous = x[row - 1]
            low = max(low, previous - joint_step)
            high = min(high, previous + joint_step)
        if joint_second is not None:
            predicted = 2.0 * x[row - 1] - x[row - 2]
            low = max(low, predicted - joint_second)
            high = min(high, predicted + joint_second)
        if low > high:
            return False
        value = x[row]
        clamped = low if value < low else (high if value > high else value)
        unchanged = unchanged + 1 if clamped == value else 0
        x[row] = clamped
    eps[free_from:, joint] = np.minimum(np.maximum(
        np.array(x[free_from:]) - x_ref[free_from:, joint], lower_free[:, joint]),
        upper_free[:, joint])
    return True


def _joint_jerk(x: np.ndarray) -> np.ndarray:
    """Return the sum of squared third differences of each column of x (N, J): (J,)."""
    jerk = _third_differences(x)
    return np.einsum('ij,ij->j', jerk, jerk)


class _RateCandidates:
    """
    Per joint, the least jerky answer so far that meets the box and the limits.

    The joints are independent (box, limits and jerk are per joint), so each joint takes the
    best of its candidates: an iterate's repair, the box answer (as it is or repaired), the
    reference repaired, and repairs pulled toward the best so far (``pull``). The answer is
    therefore never jerkier, joint by joint, than any candidate it was offered.
    """

    def __init__(self, x_ref, free_from, lower_free, upper_free, limits, room=None):
        self._x_ref, self._free_from = x_ref, free_from
        self._lower, self._upper = lower_free, upper_free
        self._limits = limits
        self._room = _repair_room(limits) if room is None else room
        num_joints = x_ref.shape[1]
        self.eps = np.zeros_like(x_ref)
        self.jerk = np.full(num_joints, np.inf)
        self.found = np.zeros(num_joints, dtype=bool)
        # (iterate, its projection onto the box (n, J), the projection's _joint_jerk) per
        # pull: the joints without limits choose among the same points (no second jerk).
        self.projections = []

    def take(self, eps: np.ndarray, joints: np.ndarray, jerk=None) -> None:
        """
        Offer eps (N, J) for ``joints`` (J,) mask, which must meet their limits already.

        ``jerk``: ``_joint_jerk(x_ref + eps)`` where the caller has it.
        """
        if jerk is None:
            jerk = _joint_jerk(self._x_ref + eps)
        better = joints & (jerk < self.jerk)
        # copyto with a (J,) mask broadcast over the rows: a third of boolean column indexing.
        np.copyto(self.eps, eps, where=better)
        np.copyto(self.jerk, jerk, where=better)
        self.found |= better

    def repair(self, eps_free: np.ndarray, joints: np.ndarray) -> np.ndarray:
        """Offer eps_free (n, J), repaired on ``joints``; return where the repair met them."""
        eps, ok = _repair_joints(self._x_ref, self._free_from, eps_free, self._lower,
                                 self._upper, self._limits, joints, self._room)
        self.take(eps, ok & joints)
        return ok & joints

    def pull(self, iterate: np.ndarray, joints: np.ndarray, time_left) -> bool:
        """
        Repair the iterate pulled toward the best so far; tell whether that best is close.

        ``close``: on ``joints`` (which have a candidate) the best is at most
        ``RATE_REPAIR_TOLERANCE`` jerkier than the projected iterate (the iterate is about
        optimal and a little outside the limits). When it is not (the iterate's own repair
        failed or cost much), the iterate pulled toward the best by ``1 - pull`` is repaired
        for each of ``RATE_RESCUE_PULLS`` while ``time_left()``: the feasible set is convex,
        so the pulled point breaks the limits by at most ``pull`` times the iterate's excess,
        and the greedy repair gets room where the iterate rides on a limit and the box at
        once (module docstring). Per joint the first repair that succeeds (the nearest to the
        iterate) competes with the best.
        """
        projected = np.minimum(np.maximum(iterate, self._lower), self._upper)
        positions = self._x_ref.copy()
        positions[self._free_from:] += projected
        jerk = _joint_jerk(positions)
        self.projections.append((iterate, projected, jerk))
        target = (1.0 + RATE_REPAIR_TOLERANCE) * float(jerk[joints].sum())
        if float(self.jerk[joints].sum()) <= target:
            return True
        anchor = self.eps[self._free_from:].copy()
        waiting = joints.copy()
        for pull in RATE_RESCUE_PULLS:
            if not waiting.any() or not time_left():
                break
            waiting &= ~self.repair(anchor + pull * (projected - anchor), waiting)
        return float(self.jerk[joints].sum()) <= target


def _rho_for(stiffness: float) -> float:
    """Return OSQP's rho for a problem whose reference jerk is ``stiffness`` box widths."""
    raw = RHO_GAIN * max(stiffness, 1e-12) ** RHO_POWER
    snapped = RHO_GRID_RATIO ** round(math.log(raw) / math.log(RHO_GRID_RATIO))
    return min(max(snapped, RHO_RANGE[0]), RHO_RANGE[1])


def _check_settings(settings: dict) -> None:
    """Raise ValueError now, not at the first solve, for an unknown or invalid OSQP setting."""
    probe = osqp.OSQP(algebra=OSQP_ALGEBRA)
    try:
        probe.setup(sparse.csc_matrix(np.ones((1, 1))), np.zeros(1),
                    sparse.csc_matrix(np.ones((1, 1))), -np.ones(1), np.ones(1), **settings)
    except (ValueError, TypeError, osqp.OSQPException) as error:
        raise ValueError(f'invalid OSQP settings {settings}: {error}') from error


def _validated(x_ref, free_from, eps_lower, eps_upper):
    """Return float arrays (x_ref, lower, upper) or raise ValueError naming the problem."""
    x_ref = np.asarray(x_ref, dtype=float)
    lower = np.asarray(eps_lower, dtype=float)
    upper = np.asarray(eps_upper, dtype=float)
    if x_ref.ndim != 2:
        raise ValueError(f'x_ref must be 2-D (rows, joints), got shape {x_ref.shape}')
    if lower.shape != x_ref.shape or upper.shape != x_ref.shape:
        raise ValueError(f'eps_lower {lower.shape} and eps_upper {upper.shape} must have the '
                         f'shape of x_ref {x_ref.shape}')
    if isinstance(free_from, bool) or not isinstance(free_from, (int, np.integer)):
        raise ValueError(f'free_from must be an integer, got {free_from!r}')
    num_rows = x_ref.shape[0]
    if not HISTORY_STEPS <= free_from <= num_rows:
        raise ValueError(f'free_from must be in [{HISTORY_STEPS}, {num_rows}] (the history rows '
                         f'are always frozen), got {free_from}')
    # A sum is NaN or inf exactly when an element is (short of overflowing near 1e308),
    # and is much cheaper than np.isfinite on every element.
    if not math.isfinite(float(x_ref.sum())):
        raise ValueError('x_ref contains NaN or inf')
    lower_free, upper_free = lower[free_from:], upper[free_from:]
    if lower_free.size:
        if not math.isfinite(float(lower_free.sum()) + float(upper_free.sum())):
            raise ValueError('eps_lower / eps_upper contain NaN or inf on free rows')
        if not (lower_free.max() <= 0.0 <= upper_free.min()):
            raise ValueError('need eps_lower <= 0 <= eps_upper on free rows (eps = 0 must be '
                             'feasible)')
    return x_ref, lower, upper
