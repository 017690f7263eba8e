//! `record`: an instance's samples and estimates, in iceoryx2's record format.

use crate::cli::RecordArgs;

pub(crate) fn run(_args: &RecordArgs) -> anyhow::Result<()> {
    anyhow::bail!("record: not built yet")
}
