//! Peak resident memory of this process, for the timing reports of `foramen register` and
//! `foramen study`.

/// The peak resident set size in bytes: `VmHWM` from `/proc/self/status` (Linux). `None`
/// where that file or field is missing (other systems).
#[must_use]
pub fn peak_resident_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    parse_vm_hwm(&status)
}

/// `VmHWM` of a `/proc/<pid>/status` text, in bytes (the kernel writes it in kB).
fn parse_vm_hwm(status: &str) -> Option<u64> {
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let mut words = line["VmHWM:".len()..].split_whitespace();
    let value: u64 = words.next()?.parse().ok()?;
    match words.next() {
        Some("kB") => value.checked_mul(1024),
        _ => None,
    }
}

/// The peak resident memory for a report: `"1234.5 MiB"`, or `"unavailable"`.
#[must_use]
pub fn describe_peak() -> String {
    peak_resident_bytes().map_or_else(
        || "unavailable".to_string(),
        |b| format!("{:.1} MiB", b as f64 / 1048576.0),
    )
}

#[cfg(test)]
mod tests {
    use super::parse_vm_hwm;

    #[test]
    fn parses_vm_hwm() {
        let s = "Name:\tforamen\nVmPeak:\t  900000 kB\nVmHWM:\t  123456 kB\nVmRSS:\t 1000 kB\n";
        assert_eq!(parse_vm_hwm(s), Some(123_456 * 1024));
        assert_eq!(parse_vm_hwm("VmRSS:\t 1000 kB\n"), None);
        assert_eq!(parse_vm_hwm("VmHWM:\t 12 MB\n"), None);
        assert_eq!(parse_vm_hwm("VmHWM:\t x kB\n"), None);
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn reads_own_peak_on_linux() {
        // This process has touched at least some memory; a peak below 1 MiB would be wrong.
        let b = super::peak_resident_bytes().expect("VmHWM on Linux");
        assert!(b > 1 << 20, "{b}");
    }
}
