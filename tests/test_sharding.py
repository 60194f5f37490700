"""frequency_sweep sharded over 8 fake CPU devices, and over 2 processes x 4 devices (gloo),
against this process's single-device run; jaxfil.distributed's environment detection.

The multi-device runs need fresh processes (this one already runs JAX on one CPU device):
tests/_sweep_worker.py does the work there and returns arrays through an .npz file.
"""

import os
import socket
import subprocess
import sys

import numpy as np
import pytest

from jaxfil.distributed import detect_cluster

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
from _sweep_worker import STATE_FIELDS, single_device_reference  # noqa: E402

WORKER = os.path.join(HERE, "_sweep_worker.py")
TIMEOUT_S = 600  # generous: the machine is shared; a healthy run takes well under a minute


def _worker_env(**extra):
    env = dict(os.environ)
    for key in list(env):
        if key.startswith(("JAXFIL_", "SLURM_", "OMPI_", "PMI_")) or key == "XLA_FLAGS":
            del env[key]
    # Fake CPU devices even on a machine with a GPU; one BLAS thread as in conftest.
    env.update(JAX_PLATFORMS="cpu", OPENBLAS_NUM_THREADS="1", **extra)
    return env


def _run_workers(mode, out_paths, envs):
    procs = [subprocess.Popen([sys.executable, WORKER, mode, str(out)], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
             for out, env in zip(out_paths, envs)]
    logs = []
    try:
        for p in procs:
            logs.append(p.communicate(timeout=TIMEOUT_S)[0])
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.communicate()
    for p, log in zip(procs, logs):
        assert p.returncode == 0, f"worker ({mode}) failed:\n{log[-4000:]}"
    return [dict(np.load(out)) for out in out_paths]


def _free_port():
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def sharded(tmp_path_factory):
    out = tmp_path_factory.mktemp("sharded") / "out.npz"
    return _run_workers("sharded", [out], [_worker_env()])[0]


@pytest.fixture(scope="module")
def multihost(tmp_path_factory):
    folder = tmp_path_factory.mktemp("multihost")
    port = _free_port()
    envs = [_worker_env(JAXFIL_COORDINATOR=f"127.0.0.1:{port}", JAXFIL_NUM_PROCESSES="2",
                        JAXFIL_PROCESS_ID=str(i)) for i in range(2)]
    return _run_workers("multihost", [folder / f"p{i}.npz" for i in range(2)], envs)


def _assert_same_states(result, prefix, reference, rel=1e-12):
    for name in STATE_FIELDS:
        got, want = result[f"{prefix}_{name}"], reference[f"ref_{name}"]
        assert got.shape == want.shape, name
        if name == "converged":
            np.testing.assert_array_equal(got, want)
            continue
        np.testing.assert_array_equal(np.isnan(got), np.isnan(want))
        scale = np.nanmax(np.abs(want))
        assert np.nanmax(np.abs(got - want)) <= rel * scale, (prefix, name)


def test_eight_devices_give_the_single_device_result(sharded):
    sweep, reference, _ = single_device_reference()
    assert sharded["device_count"] == 8
    # 12 items padded to 16 on 8 devices, some reached only by continuation, one above step-out.
    _assert_same_states(sharded, "eager8", reference)
    _assert_same_states(sharded, "jit8", reference)  # under the caller's jax.jit
    np.testing.assert_array_equal(sharded["eager8_continued"], sweep.continued)
    assert sharded["eager8_continued"].any() and not reference["ref_converged"].all()


def test_batch_is_split_over_devices_not_gathered(sharded):
    # Both compiled stages (search, final) take and return the batch as 2 items per device and
    # contain no all-gather: each device solves only its own items.
    assert bool(sharded["output_spec_batch"])
    np.testing.assert_array_equal(sharded["output_shard_shape"], [[2], [2]])
    assert sharded["hlo_all_gathers"] == 0


def test_gradient_on_eight_devices(sharded):
    _, _, grad_reference = single_device_reference()
    assert abs(sharded["grad8"] - grad_reference) <= 1e-12 * abs(grad_reference)
    assert abs(sharded["grad8"] - sharded["fd8"]) <= 1e-6 * abs(sharded["fd8"])


# slow (~80 s: two JAX processes start and compile): the default suite keeps the eight-device
# sharding and the cluster detection; `-m slow` runs the two-process path.
@pytest.mark.slow
def test_two_processes_give_the_single_process_result(multihost):
    _, reference, _ = single_device_reference()
    for i, result in enumerate(multihost):
        assert result["process_id"] == i
        assert result["process_count"] == 2
        assert result["device_count"] == 8 and result["local_device_count"] == 4
        assert str(result["collectives"]) == "gloo"
        # Each process receives the whole batch, half of it solved on the other process's devices.
        _assert_same_states(result, "global", reference)


def test_importing_jaxfil_leaves_jax_unstarted():
    # jax.distributed.initialize (and the CPU device count) must be set before JAX starts its
    # backend, and users call jaxfil.distributed.initialize() after `import jaxfil`: so importing
    # the package must not start it (e.g. no jnp.array constants at module level; use numpy).
    # Setting the CPU device count raises once the backend has started.
    code = ("import jax, jaxfil, jaxfil.distributed\n"
            "jax.config.update('jax_num_cpu_devices', 3)\n"
            "assert jax.device_count() == 3\n")
    out = subprocess.run([sys.executable, "-c", code], env=_worker_env(), capture_output=True,
                         text=True, timeout=TIMEOUT_S)
    assert out.returncode == 0, (
        "importing jaxfil started JAX's backend, so jax.distributed.initialize() can no longer be "
        "called after it: some module creates a JAX array at import time\n" + out.stderr[-1500:])


def test_detect_cluster_from_plain_variables():
    spec = detect_cluster(environ={"JAXFIL_COORDINATOR": "10.0.0.1:1234",
                                   "JAXFIL_NUM_PROCESSES": "4", "JAXFIL_PROCESS_ID": "3",
                                   "JAXFIL_LOCAL_DEVICE_IDS": "0,1"})
    assert (spec.coordinator_address, spec.num_processes, spec.process_id) == (
        "10.0.0.1:1234", 4, 3)
    assert spec.local_device_ids == (0, 1) and spec.source == "JAXFIL"


def test_detect_cluster_from_slurm_and_mpi():
    slurm = {"SLURM_JOB_ID": "77", "SLURM_STEP_NODELIST": "node[003-004]", "SLURM_NTASKS": "8",
             "SLURM_PROCID": "5", "SLURM_LOCALID": "1"}
    spec = detect_cluster(environ=slurm)
    assert (spec.num_processes, spec.process_id, spec.source) == (8, 5, "slurm")
    assert spec.coordinator_address is None  # jax derives it from the node list
    # Open MPI 5 / MPICH: ranks from the launcher, coordinator from JAXFIL_COORDINATOR.
    ompi = {"OMPI_COMM_WORLD_SIZE": "2", "OMPI_COMM_WORLD_RANK": "1",
            "JAXFIL_COORDINATOR": "head:5000"}
    spec = detect_cluster(environ=ompi)
    assert (spec.coordinator_address, spec.num_processes, spec.process_id, spec.source) == (
        "head:5000", 2, 1, "openmpi")
    spec = detect_cluster(environ={"PMI_SIZE": "3", "PMI_RANK": "2", "JAXFIL_COORDINATOR": "h:1"})
    assert (spec.num_processes, spec.process_id, spec.source) == (3, 2, "mpich")
    # Explicit arguments win over the environment.
    spec = detect_cluster("h:9", 2, 0, environ=slurm)
    assert (spec.coordinator_address, spec.num_processes, spec.process_id) == ("h:9", 2, 0)


def test_detect_cluster_single_process_and_errors():
    spec = detect_cluster(environ={})
    assert (spec.num_processes, spec.process_id, spec.source) == (1, 0, "single")
    assert not spec.is_multi_process
    with pytest.raises(ValueError, match="JAXFIL_COORDINATOR"):
        detect_cluster(environ={"PMI_SIZE": "2", "PMI_RANK": "0"})
    with pytest.raises(ValueError, match="process_id"):
        detect_cluster(environ={"JAXFIL_COORDINATOR": "h:1", "JAXFIL_NUM_PROCESSES": "2",
                                "JAXFIL_PROCESS_ID": "2"})
    with pytest.raises(ValueError, match="integer"):
        detect_cluster(environ={"SLURM_NTASKS": "two", "SLURM_PROCID": "0"})
    with pytest.raises(ValueError, match="host:port"):
        detect_cluster("localhost", 2, 0)
