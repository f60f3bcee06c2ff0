fn main() -> std::process::ExitCode {
    unimem::cli::main()
}
