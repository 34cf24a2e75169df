"""Test utilities: stand-ins, tiny configs and dataset writers shared by the tests and the benchmarks.

Nothing in himem itself imports this package. Importing it loads nothing; each submodule imports what it needs
(torch, numpy; an optional dependency such as h5py, pyarrow or av only inside the function that writes with it):

    standins   per-step stand-ins for the Stage II encoder / planner / executor, the tiny config, a HiMemWAM built
               from them and a synthetic Stage III window batch
    policy     a tiny HiMemPolicy on the stand-ins and a random episode of observations for it (serve tests, fault probes)
    lerobot    writes tiny LeRobot datasets (v3.0 and v2.1 layouts) for the importer's tests
    hdf5       writes tiny robomimic, LIBERO and RMBench (RoboTwin) HDF5 demonstrations for the importer's tests
    configs    a config dict in the layout older himem versions wrote (moved keys at their old places)
    latents    stand-in Stage I latents (RUN/latents and its manifest) for Stage II's tests
"""
