"""Hostile datagrams for the stack's UDP endpoints: a seeded generator and a rate-bounded sender.

Generator (:func:`generate`): ``n`` datagrams for one endpoint (:func:`endpoint_profile`), every
random choice drawn from ``seed`` (the same seed gives the same bytes). Kinds (:data:`KINDS`,
default mix in :data:`DEFAULT_WEIGHTS`):

=================  ==============================================================================
``random``         uniform random bytes, length 0..``max_len`` (default 2000; 30 % of them longer
                   than 280 bytes, the largest MAVLink 2 frame)
``jumbo``          random bytes of ``max_len``..``jumbo_len`` (default 65507, the largest UDP
                   datagram over IPv4); rare
``valid``          one MAVLink 1 or 2 frame of a random message type of the common dialect with
                   random field values (random payload bytes; 30 % with NaN / inf / extreme
                   integers / non-ASCII or unterminated strings written into some fields;
                   MAVLink 2 payloads trimmed or cut short as the zero-extension rule allows;
                   target fields biased to the endpoint's own ids), CRC correct
``bitflip``        a real frame with 1..8 bits flipped
``truncate``       a real frame cut short anywhere
``extend``         a real frame followed by 1..300 random bytes
``bad_crc``        a real frame with a wrong checksum
``wrong_target``   a real frame addressed to another system / component (CRC recomputed); for a
                   message without target fields: another sender id in the header
``bad_magic``      a real frame whose start byte is not a MAVLink start byte, or the other
                   version's
``length_lie``     a real frame whose length byte lies (CRC left as it was, or recomputed over
                   the bytes the lie covers)
``bad_flags``      a MAVLink 2 frame with unknown incompatibility flags (CRC correct)
``signed_garbage`` a MAVLink 2 frame with the signed flag and 13 random signature bytes (CRC
                   correct)
``concat``         2..10 of the above (frames and junk) in one datagram
=================  ==============================================================================

"Real frames" are the endpoint's own protocol (:func:`endpoint_profile` builds them with
pymavlink: the SITL's HIL frame for the autopilot's HIL client, HIL_ACTUATOR_CONTROLS for the
SITL's HIL port, commands, parameters and missions for the GCS link, ...) or random valid frames.

Obeyed frames. Some CRC-valid frames are *meant* to be obeyed by an endpoint (a disarm command
to the autopilot, a SIM_WIND_SPD change to the simulator, a sensor frame to the autopilot's HIL
client, a HEARTBEAT that takes over the simulator's silent HIL link). The profile says which
(:attr:`EndpointProfile.obeys`): no datagram of a generated set contains one (at any byte
offset, and, for an endpoint whose parser keeps bytes across datagrams, across datagram
boundaries); frames that would be are re-addressed to another system or get a wrong CRC
(:attr:`FuzzSet.repaired` counts the datagrams changed). An endpoint with MAVLink 2 signing
(``endpoint_profile(..., signed=True)``: the fuzzer has no key) must reject every unsigned or
badly signed command, so its profile obeys nothing of that kind and the commands stay in.

Sender (:class:`Blaster`): several streams (one per endpoint), each from a few source sockets,
sent as a fraction of each stream at a time (:meth:`Blaster.pump`, so that a caller can spread
them over a flight), never faster than ``max_rate_hz`` per stream and, given the room left in a
receiver's kernel queue, never more than fits; :func:`blast` sends one set at a bounded rate.
:func:`kernel_udp_stats` reads the kernel's per-socket receive-queue and drop counters (Linux
``/proc/net/udp``; ``{}`` elsewhere), to tell datagrams that reached an endpoint from datagrams
the kernel dropped. :class:`HilTap` relays the HIL link and injects datagrams from the
addresses each side trusts (the autopilot's HIL client takes datagrams from its SITL only).

Campaign (:func:`run_campaign`, :class:`CampaignOptions`): the paper flight through
``qball-sitl`` and ``qball-autopilot --experiment paper`` in lockstep while every endpoint is
fuzzed (:data:`STREAMS`), the processes' exit counters, exit codes and tracebacks collected, and
the flight compared with the same flight flown in-process (``benchmarks/faults_fuzz.py`` prints
it; ``tests/integration/test_fuzz.py`` asserts it).

The modules, one job each: :mod:`.frames` (checksum, message layouts, framing),
:mod:`.corpora` (what each endpoint speaks and obeys), :mod:`.generator` (the seeded sets),
:mod:`.senders` (sending, the HIL tap, the kernel's counters), :mod:`.campaign` (the fuzzed
paper flight), :mod:`.cli` (the command line).

Command line (one endpoint, e.g. a running autopilot's GCS link)::

    python -m qball_faults.fuzz --endpoint autopilot-gcs --to 127.0.0.1:18570 --count 100000 \\
        --rate 5000 --seed 1
"""
