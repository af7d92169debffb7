package ssg;

import java.nio.file.Path;
import java.util.Map;
import org.neo4j.dbms.api.DatabaseManagementService;
import org.neo4j.dbms.api.DatabaseManagementServiceBuilder;
import org.neo4j.graphdb.GraphDatabaseService;

/**
 * Runs the Neo4j Community engine in this JVM, configured by a neo4j.conf that {@code ssg neo4j start} writes, until the
 * process is terminated.
 *
 * <p>Arguments: {@code <home-dir> <neo4j.conf>}. Authentication is configured in the file; when it is on, the password
 * of the {@code neo4j} user is taken from the environment variable {@code SSG_LOCAL_NEO4J_PASSWORD}. SIGTERM shuts the
 * databases down cleanly through a shutdown hook, so a stop never leaves the store needing recovery.
 */
public final class Neo4jLauncher {
    private Neo4jLauncher() {}

    public static void main(String[] args) throws Exception {
        if (args.length != 2) {
            System.err.println("usage: Neo4jLauncher <home-dir> <neo4j.conf>");
            System.exit(2);
        }
        Path home = Path.of(args[0]).toAbsolutePath();
        Path conf = Path.of(args[1]).toAbsolutePath();
        DatabaseManagementService dbms = new DatabaseManagementServiceBuilder(home).loadPropertiesFromFile(conf).build();
        Runtime.getRuntime().addShutdownHook(new Thread(dbms::shutdown, "neo4j-shutdown"));

        String password = System.getenv("SSG_LOCAL_NEO4J_PASSWORD");
        if (password != null && !password.isEmpty()) {
            GraphDatabaseService system = dbms.database("system");
            try {
                system.executeTransactionally(
                        "ALTER USER neo4j SET PASSWORD $pw CHANGE NOT REQUIRED", Map.of("pw", password));
            } catch (RuntimeException e) {
                // Neo4j refuses to set the password it already has; that is the state we want.
                if (!String.valueOf(e.getMessage()).toLowerCase().contains("same")) {
                    throw e;
                }
            }
        }
        dbms.database("neo4j").executeTransactionally("RETURN 1");
        System.out.println("ssg-neo4j ready");
        System.out.flush();
        Thread.currentThread().join();
    }
}
