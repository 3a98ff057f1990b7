# SPDX-License-Identifier: GPL-3.0-or-later
"""Running the batch on a render farm: plain Python, no bpy (imported by ``batch.py`` only).

``chunks``  what a chunk file records (its fingerprint) and the checks ``--merge`` makes
            before it writes anything;
``plan``    the frame chunks of a job (balanced, as a farm manager splits them) and the
            manifest of the job's own chunk files;
``openjd``  the Open Job Description job bundle (AWS Deadline Cloud, ``openjd run``);
``flamenco_contact_shape_transfer.js``  the same job as a Flamenco job type.

See docs/farm.md.
"""
