# Build script of the offline `native` platform (written for this project, see docs/build.md):
# programs for the host, built with the system's gcc/g++ (or $CC/$CXX), run with `-t exec`.
import os

from SCons.Script import Default, DefaultEnvironment  # pylint: disable=import-error

env = DefaultEnvironment()

env.Replace(
    AR=os.environ.get("AR", "ar"),
    AS=os.environ.get("CC", "gcc"),
    CC=os.environ.get("CC", "gcc"),
    CXX=os.environ.get("CXX", "g++"),
    RANLIB=os.environ.get("RANLIB", "ranlib"),
    PROGSUFFIX="",
)

target_bin = env.BuildProgram()
env.AddPlatformTarget("exec", target_bin, env.VerboseAction("$SOURCE $PROGRAM_ARGS", "Running $SOURCE"), "Execute")
env.Alias("buildprog", target_bin, target_bin)
Default([target_bin])
