"""``qball-campaign``: Monte Carlo campaigns of in-process flights on Dask distributed.

    qball-campaign run --grid paper --seeds 100 --db campaign.sqlite --out DIR
    qball-campaign run --grid paper --seeds 100 --scheduler tcp://HOST:8786 --db ... --out ...
    qball-campaign status --db campaign.sqlite
    qball-campaign report --db campaign.sqlite --out DIR

A *grid* (controllers x wind levels x gust settings x seeds x parameter sweeps, see
:func:`load_grid`) expands into flights, one headless in-process flight each
(:func:`qball_flights.inprocess.fly_paper`). ``run`` sends the flights that the database does not
hold yet, a few per task, to a Dask cluster: an embedded ``LocalCluster`` (one single-threaded
worker per core, each driving its flight process) by default, or any running cluster
(``--scheduler`` / ``--scheduler-file``: ``dask scheduler`` + ``dask worker``, SSH, SLURM,
Kubernetes ...). The scheduling, the re-run of the tasks of a lost worker and the transport
are Dask's; this module owns the grid, the flight identity, the store and the report.

Guarantees (each has an integration test):

* **Stored once.** A flight's id is (controller, wind, seed, hash of everything else that
  defines it, the code it flies included: :func:`.grid.controller_code`) (:func:`.grid.flight_id`). Results are stored under it, so a flight that Dask re-runs
  after a lost worker, or that another campaign in the same file already flew, is stored once.
  ``run`` stores with the campaign the code it flew (:func:`.grid.code_record`): ``status``
  and ``report`` take its flights from there, whatever was edited since and wherever they run,
  and say when the files differ from what was flown (:func:`.grid.code_changes`).
* **Resumable.** ``run`` on an existing database flies only the flights without a result
  (failed flights are flown again; ok, diverged and fault ones never).
* **Bounded flights.** Every flight runs in a child process of the Dask worker thread
  (:class:`.worker.FlightProcess`): a flight that exceeds ``--flight-timeout`` wall seconds is
  killed and recorded as a failure row (the flight's id, the reason, the worker); a flight that
  raises is recorded the same way. Neither stops the other flights.
* **Flat memory.** At most a few tasks per worker thread are in flight; results stream into
  SQLite as each task finishes.

The modules, one job each: :mod:`.grid` (the grid, its expansion, the flight identity),
:mod:`.worker` (one flight in a bounded child process), :mod:`.store` (the SQLite store),
:mod:`.run` (the Dask cluster and the run), :mod:`.report` (tables and figures from the store),
:mod:`.cli` (the command line; ``python -m qball_experiments.campaign`` runs it).

The campaign's progress may be published on the zenoh bus (``--zenoh``) for
``qball-gcs monitor --bus``: ``qball/campaign/<name>/status``, schema
``qball.campaign.status/1``.
"""
